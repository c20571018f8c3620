from collections import Counter

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper
import onnx_ir as ir

from qvla_compiler.core.calib_buffer import CalibrationBuffer
import qvla_compiler.passes.smooth_linear_inputs as smoothing
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.heldout import ChannelStats
from qvla_compiler.passes.smooth_linear_inputs import LAMBDA_FLOOR, SmoothLinearInputsPass, choose_smoothing, input_groups, smoothing_factors
from qvla_compiler.core.quant_math import activation_scale, quantize_weight
from ir_testing import attention_graph, linear_graph, linear_layer, rel_err, reparameterize, run_ort

W8A8 = QuantConfig(bits="w8a8")


def _x(c=16, seed=0):
    x = np.random.default_rng(seed).standard_normal((3, 5, c)).astype(np.float32)
    x[..., 3] *= 20  # an outlier channel
    return x


def _factors(groups, absmax, alpha=0.5):
    out = {}
    for g in groups:
        w = np.max([np.abs(l.weight.const_value.numpy()).max(axis=1) for l in g.linears], axis=0)
        out[g.key] = smoothing_factors(absmax[g.key], w, alpha)
    return out


def test_factors_follow_smoothquant_formula():
    lam = smoothing_factors(np.array([4.0, 1.0, 0.0]), np.array([1.0, 4.0, 2.0]), 0.5, floor=0.0)
    np.testing.assert_allclose(lam, [2.0, 0.5, 1.25])  # a silent channel gets the median of the others


def test_factors_are_floored_relative_to_the_median():
    a = np.array([1.0, 1.0, 1.0, 1e-6])
    lam = smoothing_factors(a, np.ones(4), 0.5)
    np.testing.assert_allclose(lam, [1.0, 1.0, 1.0, LAMBDA_FLOOR])
    np.testing.assert_allclose(smoothing_factors(a, np.ones(4), 0.5, floor=0.0)[3], 1e-3, rtol=1e-5)
    assert (smoothing_factors(a * 1e3, np.ones(4), 0.5) / lam).std() < 1e-6  # invariant to a global scale


def test_norm_and_attention_producers_absorb_smoothing_exactly():
    model, layers = attention_graph(norm=True)
    x = _x()
    y0 = run_ort(model, {"x": x})[0]
    groups, skipped = input_groups(list(layers.values()), list(layers.values()))
    assert not skipped
    assert sorted(g.producer.kind for g in groups) == ["linear", "norm"]  # q/k/v via gamma, o via v
    absmax = {g.key: np.random.default_rng(1).uniform(0.5, 30, 16) for g in groups}
    ops = Counter(n.op_type for n in model.graph)
    assert SmoothLinearInputsPass(groups, _factors(groups, absmax))(model).modified
    assert Counter(n.op_type for n in model.graph) == ops
    assert rel_err(run_ort(model, {"x": x})[0], y0) < 1e-5


def test_graph_input_is_not_smoothed_and_says_why():
    model, layers = linear_graph()
    groups, skipped = input_groups(layers, layers)
    assert groups == [] and "graph input" in skipped["mm0"]


def test_shared_step_weights_reading_graph_input_are_skipped():
    model, layers = linear_graph(steps=2)
    groups, skipped = input_groups(layers, layers)
    assert groups == [] and all("graph input" in r for r in skipped.values())


# --- held-out choice of alpha, on a norm -> linear graph ------------------------------------


def _norm_linear_graph(c=32, n=48, steps=1, seed=0, shared_gamma=True, row_scale=None):
    """x (B, T, c) -> per step s: (x + s) * gamma -> MatMul(W) -> y_s; W (and gamma, if
    shared_gamma) shared by every step, as an unrolled loop's dedup'ed export has it.
    row_scale {channel: factor} scales rows of W."""
    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((c, n)) / np.sqrt(c)).astype(np.float32)
    for j, f in (row_scale or {}).items():
        w[j] *= f
    inits = [numpy_helper.from_array(w, "W")]
    nodes, outputs = [], []
    for s in range(steps):
        g = "gamma" if shared_gamma else f"gamma{s}"
        if s == 0 or not shared_gamma:
            inits.append(numpy_helper.from_array((1 + 0.1 * rng.standard_normal(c)).astype(np.float32), g))
        inits.append(numpy_helper.from_array(np.float32(s), f"shift{s}"))
        nodes += [helper.make_node("Add", ["x", f"shift{s}"], [f"h{s}"]),
                  helper.make_node("Mul", [f"h{s}", g], [f"n{s}"], name=f"norm{s}"),
                  helper.make_node("MatMul", [f"n{s}", "W"], [f"y{s}"], name=f"mm{s}")]
        outputs.append(helper.make_tensor_value_info(f"y{s}", TensorProto.FLOAT, ["B", "T", n]))
    graph = helper.make_graph(nodes, "norm_linear", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", "T", c])],
                              outputs, inits)
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10))
    layers = [linear_layer(model, f"mm{s}", region="action") for s in range(steps)]
    for s, l in enumerate(layers):
        l.weight = model.graph.initializers["W"]
        l.step = s if steps > 1 else None
    return model, layers


def _w8a8_error(model, layers, calib, held):
    """Relative L2 error of y0 on `held` after W8A8 quantization of the (smoothed) linear, the
    activation scale fitted on `calib` the way the compiler does."""
    x_value = model.graph.node("mm0").inputs[0]
    model.graph.outputs.append(x_value)
    try:
        xc = run_ort(model, {"x": calib})[-1]
        y_ref, xh = (run_ort(model, {"x": held})[i] for i in (0, -1))
    finally:
        model.graph.outputs.remove(x_value)
    s = float(activation_scale(np.percentile(np.abs(xc), W8A8.act_percentile), 8))
    wq = quantize_weight(layers[0].weight.const_value.numpy(), 8).dequantize()
    y = (np.clip(np.round(xh / s), -128, 127) * s) @ wq
    return float(np.linalg.norm(y - y_ref) / np.linalg.norm(y_ref))


def _smoothed_error(calib, held, config, c=32, row_scale=None):
    model, layers = _norm_linear_graph(c, row_scale=row_scale)
    y0 = run_ort(model, {"x": held})[0]
    transforms = reparameterize(model, layers, layers, CalibrationBuffer({"x": calib}), config)
    assert rel_err(run_ort(model, {"x": held})[0], y0) < 1e-5  # exact in float whatever was chosen
    return _w8a8_error(model, layers, calib, held), transforms["mm0"]


def _bursty(samples, c=32, t=16, seed=0):
    """Each sample drives its own few channels hard (activity that differs between samples, as
    pi0's GeGLU channels do): a new sample's loud channels were quiet in the calibration ones."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((samples, t, c)).astype(np.float32) * 0.3
    for i in range(samples):
        x[i, :, rng.choice(c, 3, replace=False)] *= 15
    return x


def test_held_out_check_refuses_smoothing_that_overfits_bursty_channels():
    calib, held = _bursty(8, seed=1), _bursty(8, seed=2)
    plain, _ = _smoothed_error(calib, held, QuantConfig(bits="w8a8", rotate=False, smooth_heldout=False))
    checked, t = _smoothed_error(calib, held, QuantConfig(bits="w8a8", rotate=False))
    unsmoothed, _ = _smoothed_error(calib, held, QuantConfig(bits="w8a8", rotate=False, smooth=0))
    assert plain > 1.5 * unsmoothed  # the failure mode: plain SmoothQuant is worse on new samples
    assert t["smooth_alpha"] < 0.5 and checked <= 1.05 * unsmoothed
    assert set(t["smooth_heldout_error"]) == {"0.0", "0.125", "0.25", "0.375", "0.5"}


def test_held_out_check_keeps_smoothing_for_systematic_outlier_channels():
    """Channels 25x louder on every sample, read by weight rows 25x smaller (a norm weight's
    outliers, as in trained LLMs): without smoothing they set the activation step for all."""
    rng = np.random.default_rng(3)
    calib, held = (rng.standard_normal((n, 16, 32)).astype(np.float32) for n in (8, 8))
    for x in (calib, held):
        x[..., [3, 11]] *= 25
    rows = {3: 1 / 25, 11: 1 / 25}
    checked, t = _smoothed_error(calib, held, QuantConfig(bits="w8a8", rotate=False), row_scale=rows)
    unsmoothed, _ = _smoothed_error(calib, held, QuantConfig(bits="w8a8", rotate=False, smooth=0), row_scale=rows)
    assert t["smoothed"] and t["smooth_alpha"] > 0
    assert checked < 0.5 * unsmoothed


def test_channel_silent_in_calibration_has_bounded_amplification(monkeypatch):
    """A channel nearly silent on the whole buffer (no held-out split can see it) that is active
    on a new input: the floor keeps 1/lambda_j within 1/rho of the median channel's."""
    rng = np.random.default_rng(0)
    calib, held = (rng.standard_normal((n, 16, 32)).astype(np.float32) for n in (8, 8))
    calib[..., 9] *= 1e-4
    plain = QuantConfig(bits="w8a8", rotate=False, smooth_heldout=False)  # alpha 0.5: the floor alone
    floored, _ = _smoothed_error(calib, held, plain)
    monkeypatch.setattr(smoothing, "LAMBDA_FLOOR", 0.0)
    unfloored, _ = _smoothed_error(calib, held, plain)
    assert unfloored > 0.15  # 1/lambda_9 ~ 100x the median channel's: channel 9 is clipped away
    assert floored < 0.4 * unfloored and floored < 0.08
    a = np.abs(calib).reshape(-1, 32).max(0)
    lam = smoothing_factors(a, np.ones(32), 0.5, floor=LAMBDA_FLOOR)
    assert np.median(lam) / lam[9] <= 1 / LAMBDA_FLOOR + 1e-6


def test_single_sample_buffer_is_not_validated():
    stats = ChannelStats(8, samples=1)
    stats.add(np.random.default_rng(0).standard_normal((1, 4, 8)), np.array([0]))
    choice = choose_smoothing(stats, np.ones((8, 4), np.float32), 0.5, W8A8)
    assert not choice.validated and choice.alpha == 0.5 and choice.factors.shape == (8,)


# --- unrolled steps sharing one weight ------------------------------------------------------


@pytest.mark.parametrize("shared_gamma", [True, False])
def test_step_copies_sharing_a_weight_get_one_factor_exactly(shared_gamma):
    model, layers = _norm_linear_graph(steps=3, shared_gamma=shared_gamma)
    x = _x(32)
    ys = run_ort(model, {"x": x})
    groups, skipped = input_groups(layers, layers)
    assert not skipped and len(groups) == 1 and len(groups[0].xs) == 3 and len(groups[0].linears) == 1
    absmax = {groups[0].key: np.abs(x).reshape(-1, 32).max(0)}
    before = model.graph.initializers["W"].const_value.numpy().copy()
    factors = _factors(groups, absmax)
    assert SmoothLinearInputsPass(groups, factors)(model).modified
    lam = factors[groups[0].key]
    np.testing.assert_allclose(model.graph.initializers["W"].const_value.numpy(), before * lam[:, None], rtol=1e-6)
    for y, y0 in zip(run_ort(model, {"x": x}), ys):
        assert rel_err(y, y0) < 1e-5


def test_step_copies_whose_norm_weight_is_also_read_elsewhere_are_skipped():
    model, layers = _norm_linear_graph(steps=2)
    gamma = model.graph.initializers["gamma"]
    extra = ir.node("Mul", [model.graph.inputs[0], gamma], name="other_reader")
    model.graph.append(extra)
    model.graph.outputs.append(extra.outputs[0])
    groups, skipped = input_groups(layers, layers)
    assert groups == [] and all("norm weight is shared" in r for r in skipped.values())


def test_weight_shared_with_a_linear_reading_another_input_is_skipped():
    model, layers = _norm_linear_graph(steps=2)
    groups, skipped = input_groups(layers[:1], layers)  # step 1's copy is not selected
    assert groups == [] and "outside this input group" in skipped["mm0"]


# --- through norm ops and attention written as one node ------------------------------------------


@pytest.mark.parametrize("form,norm,kv_heads", [
    ("onnx-4d", "rms", None), ("onnx-3d", "rms", None), ("onnx-4d", None, None),
    ("mha", "simplified", None), ("mha", "skip-simplified", None), ("gqa", "skip", None)])
def test_fused_norm_and_attention_producers_absorb_smoothing_exactly(form, norm, kv_heads):
    """RMSNormalization / SimplifiedLayerNormalization / Skip(Simplified)LayerNormalization scales (and
    SkipLayerNormalization's bias) absorb lambda like a hand-written norm's weight; the O projection's
    input through the fused attention folds into V's output channels."""
    from fused_attention_testing import feeds_for, fused_attention_graph

    model, layers = fused_attention_graph(form, norm=norm, kv_heads=kv_heads, causal=form != "onnx-3d")
    feeds = feeds_for(model)
    feeds["x"][..., 3] *= 20  # an outlier channel
    y0 = run_ort(model, feeds)[0]
    groups, skipped = input_groups(list(layers.values()), list(layers.values()))
    kinds = sorted(g.producer.kind for g in groups)
    assert not skipped if norm else set(skipped) == {"q_proj", "k_proj", "v_proj"}  # x itself: a graph input
    assert kinds == (["linear", "norm"] if norm else ["linear"])
    o_group = next(g for g in groups if g.producer.kind == "linear")
    assert o_group.producer.through_attention and o_group.producer.linear is layers["v"]
    assert o_group.producer.reason.startswith("folded through ")
    absmax = {g.key: np.random.default_rng(1).uniform(0.5, 30, 16) for g in groups}
    ops = Counter(n.op_type for n in model.graph)
    assert SmoothLinearInputsPass(groups, _factors(groups, absmax))(model).modified
    assert Counter(n.op_type for n in model.graph) == ops
    assert rel_err(run_ort(model, feeds)[0], y0) < 1e-5


@pytest.mark.parametrize("kwargs,why", [
    (dict(form="onnx-4d", kv_heads=1), "grouped-query attention: V has fewer channels"),
    (dict(form="onnx-3d", kv_heads=1), "grouped-query attention: V has fewer channels"),
    (dict(form="onnx-4d", past=2), "appends V to a past_value cache"),
    (dict(form="gqa", packed=True), "packed QKV"),
])
def test_fused_attention_v_that_cannot_absorb_smoothing_says_why(kwargs, why):
    from fused_attention_testing import fused_attention_graph

    model, layers = fused_attention_graph(norm="rms" if kwargs["form"].startswith("onnx") else None, **kwargs)
    _, skipped = input_groups([layers["o"]], list(layers.values()))
    assert why in skipped["o_proj"]


def test_compile_smooths_through_rms_normalization_and_attention_exactly():
    """The compile's smoothing pass (plain SmoothQuant, no held-out choice) on an opset-23 block."""
    from fused_attention_testing import feeds_for, fused_attention_graph

    model, layers = fused_attention_graph("onnx-4d", norm="rms", region="llm")
    calib = feeds_for(model, batch=8, seed=3)
    calib["x"][..., 5] *= 30
    y0 = run_ort(model, calib)[0]
    transforms = reparameterize(model, list(layers.values()), list(layers.values()), CalibrationBuffer(calib),
                                QuantConfig(bits="w4a8", smooth_heldout=False))
    assert {n: t["smooth_into"] for n, t in transforms.items()} == {
        "q_proj": "folded into RMSNormalization scale gamma", "k_proj": "folded into RMSNormalization scale gamma",
        "v_proj": "folded into RMSNormalization scale gamma", "o_proj": "folded through Attention into v_proj"}
    assert rel_err(run_ort(model, calib)[0], y0) < 1e-5
