from collections import Counter

import numpy as np
import pytest

from qvla_compiler.passes.insert_qdq import InsertQdqPass, LinearQuantPlan
from qvla_compiler.core.quant_math import quantize_weight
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


def test_gemm_trans_b_becomes_matmul_add():
    model, layers = linear_graph(gemm=True)
    x = np.random.default_rng(3).standard_normal((3, 64)).astype(np.float32)
    plans, qw = _plans(layers, act_bits=None)
    InsertQdqPass(plans)(model)
    assert op_types(model) == ["Add", "DequantizeLinear", "MatMul"]
    check_model(model)
    ref = x @ qw.dequantize() + layers[0].bias.const_value.numpy()
    assert rel_err(run_ort(model, {"x": x})[0], ref) < 1e-5


def test_no_plans_is_not_modified():
    model, _ = linear_graph()
    assert not InsertQdqPass([])(model).modified
    assert op_types(model) == ["Add", "MatMul"]
