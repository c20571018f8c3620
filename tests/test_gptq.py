"""GPTQ weight rounding (qvla_compiler/core/gptq.py and --weights gptq)."""

import tracemalloc

import numpy as np
import onnx
import onnx_ir as ir
import pytest
import tiny_vla

from qvla_compiler.compiler import compile_model
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.gptq import _upper_cholesky_of_inverse, factor_hessian, gptq_quantize, output_error
from qvla_compiler.passes.round_weights import HessianAccumulator, HessianGroup, hessian_budget, hessian_groups
from qvla_compiler.core.model_io import load_model
from qvla_compiler.core.quant_math import qrange, quantize_weight
from ir_testing import run_ort


def _correlated_inputs(k=64, rows=512, seed=0):
    """Activations with correlated channels and a few large ones, as a norm's output has."""
    rng = np.random.default_rng(seed)
    mix = rng.standard_normal((k, k)) / np.sqrt(k) + np.eye(k)
    x = rng.standard_normal((rows, k)) @ mix
    x[:, :4] *= 8.0
    return x.astype(np.float32)


def _hessian(x):
    acc = HessianAccumulator()
    for chunk in np.array_split(x, 3):  # streamed in pieces, as calibration batches arrive
        acc.update(chunk[None])
    return acc


def test_hessian_is_streamed_x_transpose_x():
    x = _correlated_inputs(k=16, rows=40)
    acc = _hessian(x)
    np.testing.assert_allclose(acc.h, x.astype(np.float64).T @ x, rtol=1e-12)
    assert acc.rows == 40


@pytest.mark.parametrize("bits,block,act_order", [(4, 0, False), (4, 32, False), (4, 0, True), (8, 0, False),
                                                  (4, 16, True)])
def test_gptq_output_error_is_below_round_to_nearest(bits, block, act_order):
    x = _correlated_inputs()
    w = np.random.default_rng(1).standard_normal((64, 24)).astype(np.float32) / 8
    h = _hessian(x).h
    rtn = quantize_weight(w, bits, block)
    gptq = gptq_quantize(w, h, bits, block, act_order=act_order)
    # the same grid and the same scales: only the integers differ
    np.testing.assert_array_equal(gptq.scale, rtn.scale)
    lo, hi = qrange(bits)
    assert gptq.q.dtype == np.int8 and gptq.q.min() >= lo and gptq.q.max() <= hi
    e_rtn, e_gptq = output_error(x, w, rtn.dequantize()), output_error(x, w, gptq.dequantize())
    assert e_gptq < 0.8 * e_rtn, (e_gptq, e_rtn)


def test_uncorrelated_inputs_give_round_to_nearest():
    """With a diagonal Hessian no row's error can be compensated by another: GPTQ is RTN."""
    w = np.random.default_rng(2).standard_normal((32, 8)).astype(np.float32)
    h = np.diag(np.random.default_rng(3).uniform(0.5, 2.0, 32))
    np.testing.assert_array_equal(gptq_quantize(w, h, 4).q, quantize_weight(w, 4).q)


def test_inputs_that_are_always_zero_get_zero_weights_and_a_reduced_range():
    x = _correlated_inputs(k=32)
    x[:, 5] = 0.0
    w = np.random.default_rng(4).standard_normal((32, 8)).astype(np.float32)
    q = gptq_quantize(w, _hessian(x).h, 8, qmax=63)
    assert not q.q[5].any() and np.abs(q.q).max() <= 63
    with pytest.raises(ValueError, match="does not fit"):
        gptq_quantize(w, np.eye(31), 4)


@pytest.mark.parametrize("act_order", [False, True])
def test_one_factor_serves_every_weight_of_an_input_with_the_integers_of_its_hessian(act_order):
    """q/k/v read one input: its H factored once (in H's own memory) rounds each of them to exactly
    the integers gptq_quantize finds from H itself."""
    x = _correlated_inputs(k=200)
    x[:, 9] = 0.0
    h = _hessian(x).h
    factor = factor_hessian(h.copy(), act_order=act_order, overwrite=True)
    for seed in range(3):
        w = np.random.default_rng(seed).standard_normal((200, 16)).astype(np.float32)
        np.testing.assert_array_equal(gptq_quantize(w, factor, 4, 32).q, gptq_quantize(w, h, 4, 32, act_order=act_order).q)
    with pytest.raises(ValueError, match="does not fit"):
        gptq_quantize(np.zeros((199, 4), np.float32), factor, 4)


def test_factoring_in_place_holds_at_most_two_more_matrices_of_the_hessians_size():
    """At K = 16384 one H is 2 GB: copies for the damping, the reorder, the flip and the inverse
    are what ran a real-size compile out of memory. numpy's own arrays (traced; LAPACK's work copy
    is not) peak at the factor and the inverse's half-size temporaries."""
    k = 512
    h = _hessian(_correlated_inputs(k=k, rows=2 * k)).h
    tracemalloc.start()
    try:
        factor_hessian(h, overwrite=True)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2 * 8 * k * k, peak / (8 * k * k)


def test_hessian_groups_keep_a_shared_input_in_one_group_and_fit_the_budget():
    mb = 2**20
    # q/k/v read one input (K = 256: 0.5 MB), o its own, two steps of one MLP weight read two inputs
    readers = [("q", "x", 256), ("k", "x", 256), ("v", "x", 256), ("o", "attn", 256),
               ("up", "h0", 512), ("up", "h1", 512), ("down", "m", 1024)]
    assert hessian_groups(readers, 64 * mb) == [HessianGroup(("q", "k", "v", "o", "up", "down"),
                                                             ("x", "attn", "h0", "h1", "m"), 8 * (2 * 256**2 + 2 * 512**2 + 1024**2))]
    groups = hessian_groups(readers, 1 * mb)
    assert [g.weights for g in groups] == [("q", "k", "v", "o"), ("up",), ("down",)]
    assert [g.inputs for g in groups] == [("x", "attn"), ("h0", "h1"), ("m",)]
    assert groups[-1].bytes == 8 * mb > 1 * mb  # a unit over the budget is a group of its own
    # a weight reading an input another weight reads joins that weight's unit wherever it comes
    assert [g.weights for g in hessian_groups([("a", "x", 64), ("b", "y", 64), ("c", "x", 64)], 1)] == [("a", "c"), ("b",)]
    assert hessian_groups([], mb) == []


def test_rounding_in_groups_gives_the_integer_weights_of_one_group(gr00t_dynamo_onnx):
    """A budget too small for any two Hessians makes every unit its own group, collected in its own
    pass over the buffer: the same integer weights as one group collected with the calibration."""
    buf = CalibrationBuffer(tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=16, seed=1))
    ints, groups = {}, {}
    for budget in (256.0, 1e-6):
        result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w4a8", gptq_memory=budget))
        assert result.report["census"]["selected"] == result.report["census"]["on_integer_kernel"] > 0
        groups[budget] = result.report["gptq"]["hessian_groups"]
        ints[budget] = {n: v.const_value.numpy().tobytes() for n, v in result.model.graph.initializers.items()
                        if v.const_value is not None and v.dtype in (ir.DataType.INT4, ir.DataType.INT8)}
    assert groups[256.0] == 1 < groups[1e-6]
    assert ints[256.0] == ints[1e-6] != {}


@pytest.mark.parametrize("k", [7, 128, 300])  # below, at and above the recursion's leaf size
def test_the_upper_cholesky_factor_of_the_inverse_hessian(k):
    x = _correlated_inputs(k=k, rows=4 * k).astype(np.float64)
    h = x.T @ x + 1e-3 * np.eye(k)
    u = _upper_cholesky_of_inverse(h)
    assert np.array_equal(u, np.triu(u)) and np.all(np.diag(u) > 0)
    np.testing.assert_allclose(u.T @ u @ h, np.eye(k), atol=1e-8)


def test_the_default_hessian_budget_is_half_the_weights_and_at_least_256_mb():
    mb = 2**20
    assert hessian_budget(1024 * mb, None) == 512 * mb
    assert hessian_budget(4 * mb, None) == 256 * mb
    assert hessian_budget(4 * mb, 1.5) == int(1.5 * mb)


def test_gptq_needs_a_buffer_and_a_valid_damping():
    with pytest.raises(QvlaInputError, match="gptq_damp"):
        QuantConfig(weights="gptq", gptq_damp=0.0)
    with pytest.raises(QvlaInputError, match="gptq_memory"):
        QuantConfig(gptq_memory=0)
    with pytest.raises(QvlaInputError, match="weights must be one of"):
        QuantConfig(weights="awq")


@pytest.mark.parametrize("bits", ["w4a8", "w4a16"])
def test_compile_with_gptq_ends_on_integer_kernels_and_lowers_the_error(gr00t_dynamo_onnx, bits):
    buf = CalibrationBuffer(tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=16, seed=1))
    held_out = tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=8, seed=5)
    ref = run_ort(load_model(gr00t_dynamo_onnx), held_out)[0]
    errors, ints = {}, {}
    for weights in ("rtn", "gptq"):
        result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits=bits, weights=weights))
        onnx.checker.check_model(ir.serde.serialize_model(result.model))
        census = result.report["census"]
        assert census["selected"] == census["on_integer_kernel"] > 0
        y = run_ort(result.model, held_out, optimize=True)[0]
        errors[weights] = float(np.abs(y - ref).mean() / np.abs(ref).mean())
        ints[weights] = {n: v.const_value.numpy().tobytes() for n, v in result.model.graph.initializers.items()
                         if v.const_value is not None and v.dtype in (ir.DataType.INT4, ir.DataType.INT8, ir.DataType.UINT8)}
        assert result.report["config"]["weights"] == weights
    assert ints["rtn"].keys() == ints["gptq"].keys() and ints["rtn"] != ints["gptq"]
    assert errors["gptq"] < errors["rtn"], errors


def test_gptq_without_a_buffer_is_refused(gr00t_dynamo_onnx):
    with pytest.raises(QvlaInputError, match="--weights gptq.*calibration buffer"):
        compile_model(load_model(gr00t_dynamo_onnx), None, QuantConfig(bits="w4a16", weights="gptq"))


def test_the_default_rounds_by_gptq_with_a_buffer_and_to_nearest_without(gr00t_dynamo_onnx):
    assert QuantConfig().weights is None
    assert QuantConfig().resolved_for(True).weights == "gptq" and QuantConfig().resolved_for(False).weights == "rtn"
    assert QuantConfig(weights="rtn").resolved_for(True).weights == "rtn"
    buf = CalibrationBuffer(tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=16, seed=1))
    with_buffer = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w4a16"))
    without = compile_model(load_model(gr00t_dynamo_onnx), None, QuantConfig(bits="w4a16"))
    assert with_buffer.report["config"]["weights"] == "gptq" and without.report["config"]["weights"] == "rtn"
    explicit = compile_model(load_model(gr00t_dynamo_onnx), None, QuantConfig(bits="w4a16", weights="rtn"))
    int_bytes = lambda m: {n: v.const_value.numpy().tobytes() for n, v in m.graph.initializers.items()  # noqa: E731
                           if v.dtype in (ir.DataType.INT4, ir.DataType.UINT8)}
    assert int_bytes(without.model) == int_bytes(explicit.model) != int_bytes(with_buffer.model) != {}


def test_the_default_activation_clip_is_the_percentile_at_a4_and_mse_otherwise(gr00t_dynamo_onnx):
    assert QuantConfig().act_clip is None
    assert {b: QuantConfig(bits=b).resolved_for(True).act_clip for b in ("w4a4", "w4a8", "w8a8", "w4a16")} == {
        "w4a4": "percentile", "w4a8": "mse", "w8a8": "mse", "w4a16": "mse"}
    assert QuantConfig(bits="w4a4", act_clip="mse").resolved_for(True).act_clip == "mse"
    buf = CalibrationBuffer(tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=16, seed=1))

    def scales(**kw):
        result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(weights="rtn", atm=False, ohb=False, **kw))
        return result.report["config"]["act_clip"], [l["act_scale"] for l in result.report["layers"]]

    for bits, implied, other in (("w4a4", "percentile", "mse"), ("w4a8", "mse", "percentile")):
        clip, default = scales(bits=bits)
        assert clip == implied and default == scales(bits=bits, act_clip=implied)[1]
        assert default != scales(bits=bits, act_clip=other)[1]  # the choice is not a no-op on this buffer
