from collections import Counter

import numpy as np
import pytest

from qvla_compiler.passes.insert_qdq import InsertQdqPass, LinearQuantPlan
from qvla_compiler.core.quant_math import quantize_weight
from qvla_compiler.passes.split_gemm import split_gemm
from ir_testing import check_model, linear_graph, op_types, rel_err, run_ort


def _plans(layers, bits=8, act_bits=8, block=0, scale=0.05):
    layer = layers[0]
    w = layer.weight.const_value.numpy()
    qw = quantize_weight(w.T if layer.transposed else w, bits, block)
    return [LinearQuantPlan(l, qw, scale if act_bits else None, act_bits) for l in layers], qw


def _fake_quant(x, scale, bits):
    lo, hi = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    return np.clip(np.round(x / scale), lo, hi) * scale


@pytest.mark.parametrize("bits,act_bits,block,opset", [(8, 8, 0, 18), (4, 8, 0, 21), (4, 8, 32, 21), (8, None, 0, 18), (4, 4, 0, 21)])
def test_matmul_add_gets_exact_qdq(bits, act_bits, block, opset):
    model, layers = linear_graph(opset=opset)
    x = np.random.default_rng(1).standard_normal((2, 5, 64)).astype(np.float32)
    plans, qw = _plans(layers, bits, act_bits, block)
    result = InsertQdqPass(plans)(model)
    assert result.modified
    expected_ops = ["Add", "DequantizeLinear", "MatMul"] + (["DequantizeLinear", "QuantizeLinear"] if act_bits else [])
    assert op_types(model) == sorted(expected_ops)
    assert "W" not in model.graph.initializers  # the float weight is gone
    check_model(model)
    xq = _fake_quant(x, 0.05, act_bits) if act_bits else x
    ref = xq @ qw.dequantize() + layers[0].bias.const_value.numpy()
    assert rel_err(run_ort(model, {"x": x})[0], ref) < 1e-5


def test_weight_shared_by_steps_through_transpose_gets_one_dequantize():
    model, layers = linear_graph(transposed=True, steps=3)
    plans, _ = _plans(layers)
    InsertQdqPass(plans)(model)
    ops = Counter(n.op_type for n in model.graph)
    # one weight DQ shared by 3 steps, one activation Q/DQ pair for the shared input, no Transpose
    assert ops == Counter({"MatMul": 3, "Add": 3, "DequantizeLinear": 2, "QuantizeLinear": 1})
    check_model(model)
    x = np.random.default_rng(2).standard_normal((1, 4, 64)).astype(np.float32)
    outs = run_ort(model, {"x": x})
    np.testing.assert_array_equal(outs[0], outs[2])


def test_a_gemm_is_refused_and_once_split_gets_qdq_on_its_matmul():
    model, layers = linear_graph(gemm=True)
    x = np.random.default_rng(3).standard_normal((3, 64)).astype(np.float32)
    plans, qw = _plans(layers, act_bits=None)
    with pytest.raises(ValueError, match="split a Gemm first"):
        InsertQdqPass(plans)(model)
    plans, qw = _plans([split_gemm(model.graph, layers[0])], act_bits=None)
    InsertQdqPass(plans)(model)
    assert op_types(model) == ["Add", "DequantizeLinear", "MatMul"]  # the Transpose is folded into W_q
    check_model(model)
    ref = x @ qw.dequantize() + layers[0].bias.const_value.numpy()
    assert rel_err(run_ort(model, {"x": x})[0], ref) < 1e-5


def test_no_plans_is_not_modified():
    model, _ = linear_graph()
    assert not InsertQdqPass([])(model).modified
    assert op_types(model) == ["Add", "MatMul"]


# float16 / bfloat16 models: scales in the model's type, exact against numpy on the rounded values

import ml_dtypes  # noqa: E402
import onnx_ir as ir  # noqa: E402
import onnxruntime as ort  # noqa: E402
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from qvla_compiler.core.quant_math import QuantizedWeight, representable_scale  # noqa: E402
from qvla_compiler.core.float_types import convert_float_type, np_dtype  # noqa: E402
from ir_testing import linear_layer  # noqa: E402

FLOAT_TYPES = {"float16": ir.DataType.FLOAT16, "bfloat16": ir.DataType.BFLOAT16}


def _low_precision_linear(dtype, opset=21, **kw):
    model, layers = linear_graph(opset=opset, **kw)
    convert_float_type(model, ir.DataType.FLOAT, dtype)
    return model, layers


@pytest.mark.parametrize("dtype", list(FLOAT_TYPES))
@pytest.mark.parametrize("bits,act_bits,block", [(8, 8, 0), (4, 8, 0), (4, 8, 32), (8, None, 0), (4, None, 0), (4, 4, 0)])
def test_low_precision_linear_gets_qdq_in_its_own_type(dtype, bits, act_bits, block):
    dt = FLOAT_TYPES[dtype]
    model, layers = _low_precision_linear(dt)
    layer = layers[0]
    w = layer.weight.const_value.numpy().astype(np.float32)
    qw = quantize_weight(w, bits, block, scale_dtype=np_dtype(dt))
    s_x = float(representable_scale(0.05, np_dtype(dt)))
    InsertQdqPass([LinearQuantPlan(layer, qw, 0.05 if act_bits else None, act_bits)])(model)
    expected_ops = ["Add", "DequantizeLinear", "MatMul"] + (["DequantizeLinear", "QuantizeLinear"] if act_bits else [])
    assert op_types(model) == sorted(expected_ops)
    scales = [n.inputs[1] for n in model.graph if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    assert {s.const_value.dtype for s in scales} == {dt}  # ORT: T1/T2 of Q/DQ bound to x's type
    check_model(model)
    x = np.random.default_rng(4).standard_normal((2, 5, 64)).astype(np.float32)
    x_low = x.astype(np_dtype(dt))
    xr = x_low.astype(np.float32)
    xq = _fake_quant(xr, s_x, act_bits) if act_bits else xr
    b = layer.bias.const_value.numpy().astype(np.float32)
    ref = xq @ qw.dequantize() + b
    y = run_ort(model, {"x": x_low})[0]  # bfloat16: ORT runs the session's exact float32 copy
    assert y.dtype == np.float32 if dt == ir.DataType.BFLOAT16 else y.dtype == np.float16
    # float16: ORT rounds the MatMul's output to float16; bfloat16: the float32 copy is exact
    assert rel_err(y.astype(np.float32), ref) < (2e-3 if dt == ir.DataType.FLOAT16 else 1e-5)


def test_float16_scales_are_rounded_for_the_clip_search_and_never_zero():
    w = np.random.default_rng(0).standard_normal((64, 8)).astype(np.float32)
    w[:, 3] *= 1e-7  # a column whose float16 scale would be a subnormal or 0
    qw = quantize_weight(w, 4, scale_dtype=np.float16)
    assert np.array_equal(qw.scale.astype(np.float16).astype(np.float32), qw.scale)
    assert qw.scale.min() >= np.finfo(np.float16).tiny
    bf = quantize_weight(w, 8, scale_dtype=ml_dtypes.bfloat16)
    assert np.array_equal(bf.scale.astype(ml_dtypes.bfloat16).astype(np.float32), bf.scale)
    # float32: the scales as they always were
    assert np.array_equal(quantize_weight(w, 4).scale, quantize_weight(w, 4, scale_dtype=np.float32).scale)


# Finding 11 (issue 18): ORT's ReluQuantFusion (a level-2 CPU rewrite) drops a Relu feeding a
# QuantizeLinear whose zero point it takes for the type's minimum; for an INT4 zero point it does
# not look at the value, so Relu -> Q(int4, zero point 0) lost the Relu under the default level.


def _relu_mlp(seed=0):
    """x @ W1 + b1 -> Relu -> @ W2 + b2 on dyadic values (multiples of powers of two, small):
    every float operation below is exact in float32 in any order, so each ORT level must give
    the numpy result bit for bit, and a dropped Relu cannot hide in rounding noise."""
    rng = np.random.default_rng(seed)
    q1, q2 = rng.integers(-8, 8, (16, 32)).astype(np.int8), rng.integers(-8, 8, (32, 8)).astype(np.int8)
    w1, w2 = QuantizedWeight(q1, np.full(32, 0.125, np.float32), 4, 0), QuantizedWeight(q2, np.full(8, 0.125, np.float32), 4, 0)
    b1 = (rng.integers(-8, 8, 32) * 0.0625).astype(np.float32)
    b2 = (rng.integers(-8, 8, 8) * 0.0625).astype(np.float32)
    nodes = [helper.make_node("MatMul", ["x", "W1"], ["h0"], name="fc1"), helper.make_node("Add", ["h0", "b1"], ["h1"]),
             helper.make_node("Relu", ["h1"], ["r"]),
             helper.make_node("MatMul", ["r", "W2"], ["y0"], name="fc2"), helper.make_node("Add", ["y0", "b2"], ["y"])]
    inits = [(w1.dequantize(), "W1"), (b1, "b1"), (w2.dequantize(), "W2"), (b2, "b2")]
    graph = helper.make_graph(nodes, "relu_mlp", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 16])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 8])],
                              [numpy_helper.from_array(a, n) for a, n in inits])
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 21)], ir_version=10))
    return model, (w1, b1, w2, b2)


LEVELS = [ort.GraphOptimizationLevel.ORT_DISABLE_ALL, ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
          ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED, ort.GraphOptimizationLevel.ORT_ENABLE_ALL]


def test_a4_after_relu_computes_the_emulated_result_at_every_ort_level():
    from qvla_compiler.core.probes import make_session

    model, (w1, b1, w2, b2) = _relu_mlp()
    s1, s2 = 0.25, 0.5
    InsertQdqPass([LinearQuantPlan(linear_layer(model, "fc1"), w1, s1, 4),
                   LinearQuantPlan(linear_layer(model, "fc2"), w2, s2, 4)])(model)
    check_model(model)
    act_q = [n for n in model.graph if n.op_type == "QuantizeLinear"]
    assert len(act_q) == 2 and all(len(q.inputs) == 2 and q.attributes.get_int("output_dtype") == ir.DataType.INT4
                                   for q in act_q)
    x = (np.random.default_rng(5).integers(-10, 10, (64, 16)) * 0.25).astype(np.float32)
    h = np.maximum(_fake_quant(x, s1, 4) @ w1.dequantize() + b1, 0.0)
    assert (_fake_quant(x, s1, 4) @ w1.dequantize() + b1 < -s2).mean() > 0.2  # what a dropped Relu would let through
    ref = _fake_quant(h, s2, 4) @ w2.dequantize() + b2
    for level in LEVELS:
        y = make_session(model, threads=1, level=level).run(None, {"x": x})[0]
        # the old form (explicit INT4 zero point 0): max error 1.26 of max |y| at EXTENDED and ALL
        assert np.array_equal(y, ref), (level, rel_err(y, ref))


# Issue 18, corpus class F5: with an int8 zero point, ORT 1.32's default level failed to load the
# QDQ linear of a model with fixed shapes (MatMulAddFusion reshapes the input, QDQPropagation
# copies the QuantizeLinear across the Reshape with output_dtype INT8, QDQS8ToU8 makes its zero
# point uint8: "output_dtype INT8 does not match y_zero_point type UINT8"). A8 is uint8 / 128 now.
@pytest.mark.parametrize("level", ["ORT_DISABLE_ALL", "ORT_ENABLE_BASIC", "ORT_ENABLE_EXTENDED", "ORT_ENABLE_ALL"])
def test_a8_qdq_on_fixed_shapes_loads_and_is_exact_at_every_ort_level(level):
    from qvla_compiler.core.probes import make_session

    model, layers = linear_graph(opset=21)
    model.graph.inputs[0].shape = ir.Shape([1, 5, 64])  # a fixed-batch export
    plans, qw = _plans(layers, bits=8, act_bits=8)
    InsertQdqPass(plans)(model)
    zps = [n.inputs[2].const_value.numpy() for n in model.graph if n.op_type == "QuantizeLinear"]
    assert [(z.dtype, int(z)) for z in zps] == [(np.uint8, 128)]
    check_model(model)
    x = np.random.default_rng(5).standard_normal((1, 5, 64)).astype(np.float32)
    session = make_session(model, level=getattr(ort.GraphOptimizationLevel, level))
    ref = _fake_quant(x, 0.05, 8) @ qw.dequantize() + layers[0].bias.const_value.numpy()
    # the fused kernels (EXTENDED, ALL) add int32 accumulation's rounding only
    assert rel_err(session.run(None, {"x": x})[0], ref) < 1e-5
