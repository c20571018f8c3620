import numpy as np

from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.results import Roles
from qvla_compiler.passes.split_gemm import SplitGemm, split_gemm
from ir_testing import compile_results, linear_graph, op_types, rel_err, run_ort


def test_gemm_trans_b_becomes_transpose_matmul_add_exactly():
    model, layers = linear_graph(gemm=True)
    x = np.random.default_rng(0).standard_normal((3, 64)).astype(np.float32)
    ref = run_ort(model, {"x": x})[0]
    new = split_gemm(model.graph, layers[0])
    assert op_types(model) == ["Add", "MatMul", "Transpose"]
    assert (new.node.op_type, new.node.name, new.bias_add.op_type, new.output.name) == ("MatMul", "gemm", "Add", "y0")
    assert layers[0].node.op_type == "Gemm"  # the caller's record is not edited
    assert rel_err(run_ort(model, {"x": x})[0], ref) < 1e-6


def test_pass_rewrites_selected_gemms_and_updates_the_roles():
    model, layers = linear_graph(gemm=True)
    results = compile_results(QuantConfig(), layers=layers)
    assert SplitGemm(results)(model).modified
    assert [l.node.op_type for l in results[Roles].layers] == ["MatMul"]
    assert not SplitGemm(results)(model).modified  # nothing left to split


def test_unselected_gemm_is_left_alone():
    model, layers = linear_graph(gemm=True)
    results = compile_results(QuantConfig(layout="dit-mlp"), layers=layers)  # an llm linear: not selected
    assert not SplitGemm(results)(model).modified
    assert op_types(model) == ["Gemm"]
