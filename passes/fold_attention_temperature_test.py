from collections import Counter

import numpy as np
import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.passes.fold_attention_temperature import (
    ALPHA_CLIP, FoldAttentionTemperaturePass, HeadScale, attention_temperature)
from qvla_compiler.ir.attention_sites import find_sites, measure
from qvla_compiler.ir.linear import weight_key
from ir_testing import attention_graph, run_ort


def _buffer(c=16, n=6, seed=3):
    return CalibrationBuffer({"x": np.random.default_rng(seed).standard_normal((n, 7, c)).astype(np.float32)})


def test_alpha_is_clipped_and_neutral_band_is_exactly_one():
    alpha = attention_temperature(np.array([1.0, 1.0, 1.0, 1.0]), np.array([0.5, 2.0, 1.03, 0.97]))
    assert alpha[0] == pytest.approx(ALPHA_CLIP[1]) and alpha[1] == pytest.approx(ALPHA_CLIP[0])
    assert alpha[2] == 1.0 and alpha[3] == 1.0


def test_known_temperature_drift_is_recovered_within_two_percent():
    teacher, _ = attention_graph(k_scale=1.0)
    student, layers = attention_graph(k_scale=1.2)  # logits 1.2x too sharp: alpha should be 1/1.2
    buf = _buffer()
    sites_t = find_sites(list(attention_graph()[1].values()))
    sites_s = find_sites(list(layers.values()))
    key = weight_key(layers["q"])
    std_t = measure(teacher, sites_t, buf, 4).logit_std[key]
    std_s = measure(student, sites_s, buf, 4).logit_std[key]
    alpha = attention_temperature(std_t, std_s)
    assert np.allclose(alpha, 1 / 1.2, rtol=0.02)
    ops_before = Counter(n.op_type for n in student.graph)
    assert FoldAttentionTemperaturePass([HeadScale(layers["q"], alpha)])(student).modified
    assert Counter(n.op_type for n in student.graph) == ops_before  # constants only
    std_after = measure(student, sites_s, buf, 4).logit_std[key]
    assert np.allclose(std_after, std_t, rtol=0.02)


def test_fold_scales_exactly_the_heads_logits():
    model, layers = attention_graph(heads=2)
    x = _buffer().arrays["x"]
    alpha = np.array([1.2, 0.9], np.float32)
    ref, _ = attention_graph(heads=2)
    # reference: scale the logits of each head explicitly by editing W_q/b_q columns in numpy
    wq = ref.graph.initializers["Wq"].const_value.numpy() * np.repeat(alpha, 8)[None, :]
    bq = ref.graph.initializers["bq"].const_value.numpy() * np.repeat(alpha, 8)
    import onnx_ir as ir
    ref.graph.initializers["Wq"].const_value = ir.tensor(wq)
    ref.graph.initializers["bq"].const_value = ir.tensor(bq)
    FoldAttentionTemperaturePass([HeadScale(layers["q"], alpha)])(model)
    np.testing.assert_allclose(run_ort(model, {"x": x})[0], run_ort(ref, {"x": x})[0], rtol=1e-5, atol=1e-6)


def test_all_ones_is_not_modified():
    model, layers = attention_graph()
    assert not FoldAttentionTemperaturePass([HeadScale(layers["q"], np.ones(2, np.float32))])(model).modified


# --- attention written as one node: logits probed on an expansion in the probe copy only ------------


@pytest.mark.parametrize("kwargs", [
    dict(form="onnx-4d", causal=True), dict(form="onnx-3d", kv_heads=1, scale=0.5), dict(form="onnx-4d", mask="bool"),
    dict(form="mha", causal=True), dict(form="gqa", kv_heads=1), dict(form="gqa", packed=True, kv_heads=1)],
    ids=lambda kw: "-".join(f"{k}={v}" for k, v in kw.items()))
def test_fused_attention_temperature_drift_is_recovered_and_the_node_is_untouched(kwargs):
    from fused_attention_testing import feeds_for, fused_attention_graph

    teacher, t_layers = fused_attention_graph(**kwargs)
    student, layers = fused_attention_graph(k_scale=1.2, **kwargs)  # logits 1.2x too sharp
    buf = CalibrationBuffer(feeds_for(teacher, batch=6, tokens=7, seed=3))
    sites_t, sites_s = find_sites(list(t_layers.values())), find_sites(list(layers.values()))
    key = weight_key(layers["q"])
    assert sites_s.logits[key] == ["ctx/qvla_logits"] and sites_s.fused == {"ctx/qvla_logits": "ctx"}
    assert sites_s.q_channels.get(key) == (16 if kwargs.get("packed") else None)  # packed QKV: Q is 16 of 32 columns
    before = [(n.op_type, dict(n.attributes)) for n in student.graph]
    std_t = measure(teacher, sites_t, buf, 4).logit_std[key]
    std_s = measure(student, sites_s, buf, 4).logit_std[key]
    assert std_t.shape == (2,)  # one per query head (GQA: KV repeated to the query heads)
    assert [(n.op_type, dict(n.attributes)) for n in student.graph] == before  # measured on a clone
    alpha = attention_temperature(std_t, std_s)
    assert np.allclose(alpha, 1 / 1.2, rtol=0.02)
    fold = HeadScale(layers["q"], alpha, sites_s.q_channels.get(key))
    assert FoldAttentionTemperaturePass([fold])(student).modified
    assert [(n.op_type, dict(n.attributes)) for n in student.graph] == before  # constants only, the op untouched
    assert not any("qvla" in (v.name or "") for n in student.graph for v in n.outputs)
    assert np.allclose(measure(student, sites_s, buf, 4).logit_std[key], std_t, rtol=0.02)


def test_packed_qkv_fold_scales_only_the_q_columns():
    from fused_attention_testing import fused_attention_graph

    model, layers = fused_attention_graph("gqa", packed=True, kv_heads=1)
    w0 = layers["q"].weight.const_value.numpy().copy()
    FoldAttentionTemperaturePass([HeadScale(layers["q"], np.array([1.2, 0.9], np.float32), 16)])(model)
    w = layers["q"].weight.const_value.numpy()
    np.testing.assert_allclose(w[:, :8], w0[:, :8] * 1.2, rtol=1e-6)
    np.testing.assert_allclose(w[:, 8:16], w0[:, 8:16] * 0.9, rtol=1e-6)
    np.testing.assert_array_equal(w[:, 16:], w0[:, 16:])  # K and V columns keep their scale


def test_fused_forms_without_an_expansion_are_skipped_with_the_reason():
    from onnx import TensorProto, helper
    import onnx_ir as ir
    from qvla_compiler.ir.linear import LinearLayer

    q = helper.make_tensor_value_info
    x = q("x", TensorProto.FLOAT, ["B", 4, 16])
    nodes = [helper.make_node("MatMul", ["x", "W"], ["q"], name="q_proj"),
             helper.make_node("GroupQueryAttention", ["q", "x", "x", "pk", "pv", "sk", "tot"], ["y", "pko", "pvo"],
                              domain="com.microsoft", num_heads=2, kv_num_heads=2, name="gqa")]
    graph = helper.make_graph(nodes, "g", [x, q("pk", TensorProto.FLOAT, None), q("pv", TensorProto.FLOAT, None),
                                           q("sk", TensorProto.INT32, None), q("tot", TensorProto.INT32, None)],
                              [q("y", TensorProto.FLOAT, None)],
                              [helper.make_tensor("W", TensorProto.FLOAT, [16, 16], np.ones(256, np.float32))])
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17),
                                                                  helper.make_opsetid("com.microsoft", 1)]))
    node = model.graph.node("q_proj")
    layer = LinearLayer(node, node.inputs[1], None, False, None, None, "q", "action", None, "q_proj", 16, 16)
    sites = find_sites([layer])
    assert not sites.q and sites.skipped == {"q_proj": "GroupQueryAttention with a KV cache (past_key/past_value) is not expanded"}


def test_the_neutral_band_is_the_configured_one():
    drift = np.array([1.03, 0.97, 1.01])
    assert attention_temperature(np.ones(3), drift).tolist() == [1.0, 1.0, 1.0]  # METHOD.md's 0.05
    assert np.allclose(attention_temperature(np.ones(3), drift, neutral=0.02), [1 / 1.03, 1 / 0.97, 1.0])

