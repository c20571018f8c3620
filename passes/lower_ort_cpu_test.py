import numpy as np
import pytest

from qvla_compiler.census import INTEGER_KERNELS, kernels_in_ort
from qvla_compiler.passes.insert_qdq import InsertQdqPass, LinearQuantPlan
from qvla_compiler.passes.lower_ort_cpu import LowerToOrtCpuPass
from qvla_compiler.core.quant_math import quantize_weight
from ir_testing import check_model, linear_graph, op_types, rel_err, run_ort


def _qdq_model(bits, act_bits, block, opset=21, **kw):
    model, layers = linear_graph(opset=opset, **kw)
    layer = layers[0]
    w = layer.weight.const_value.numpy()
    qw = quantize_weight(w.T if layer.transposed else w, bits, block)
    InsertQdqPass([LinearQuantPlan(l, qw, 0.05 if act_bits else None, act_bits) for l in layers])(model)
    return model


X = np.random.default_rng(7).standard_normal((2, 5, 64)).astype(np.float32)

CASES = {
    # (weight bits, act bits, block): (ops after lowering, max rel. error vs the QDQ model)
    (8, 8, 0): (["MatMulIntegerToFloat", "QuantizeLinear"], 1e-5),
    (4, 8, 0): (["Cast", "MatMulIntegerToFloat", "QuantizeLinear"], 1e-5),
    (4, 4, 0): (["Clip", "Cast", "MatMulIntegerToFloat", "QuantizeLinear"], 1e-5),
    (4, None, 0): (["MatMulNBits"], 1e-5),
    (8, None, 0): (["MatMulNBits"], 1e-5),
    (4, None, 32): (["MatMulNBits"], 1e-5),
    # blocked A8: MatMulNBits re-quantizes activations per block at run time (not the static scale)
    (4, 8, 32): (["MatMulNBits"], 5e-2),
}


@pytest.mark.parametrize("bits,act_bits,block", list(CASES))
def test_qdq_linear_lowers_to_one_integer_kernel(bits, act_bits, block):
    qdq = _qdq_model(bits, act_bits, block)
    expected = run_ort(qdq, {"x": X})[0]
    model = _qdq_model(bits, act_bits, block)
    lowering = LowerToOrtCpuPass()
    assert lowering(model).modified
    ops, tol = CASES[(bits, act_bits, block)]
    assert op_types(model) == sorted(ops)
    assert not lowering.skipped
    check_model(model)
    assert rel_err(run_ort(model, {"x": X})[0], expected) < tol
    # what ORT actually runs: the producer of y0 in its optimized graph
    assert kernels_in_ort(model, {"y0": "y0"})["y0"] in INTEGER_KERNELS


def test_steps_sharing_weight_all_lowered_and_transpose_gone():
    model = _qdq_model(8, 8, 0, opset=18, transposed=True, steps=3)
    LowerToOrtCpuPass()(model)
    # one quantized activation serves the three steps reading the same input
    assert op_types(model) == ["MatMulIntegerToFloat"] * 3 + ["QuantizeLinear"]
    kernels = kernels_in_ort(model, {f"y{s}": f"y{s}" for s in range(3)})
    assert set(kernels.values()) == {"MatMulIntegerToFloat"}


def test_int4_weight_shared_by_steps_is_widened_once():
    model = _qdq_model(4, 8, 0, opset=21, transposed=True, steps=3)
    LowerToOrtCpuPass()(model)
    assert op_types(model) == ["Cast"] + ["MatMulIntegerToFloat"] * 3 + ["QuantizeLinear"]


def test_float_graph_is_left_alone():
    model, _ = linear_graph()
    assert not LowerToOrtCpuPass()(model).modified
    assert op_types(model) == ["Add", "MatMul"]


def test_k_below_nbits_block_is_reported_not_lowered():
    model = _qdq_model(4, None, 0, k=8)
    lowering = LowerToOrtCpuPass()
    lowering(model)
    assert "mm0" in lowering.skipped and "MatMul" in op_types(model)
