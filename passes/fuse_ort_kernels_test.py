from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import helper

from qvla_compiler.passes.fuse_ort_kernels import FuseOrtKernels
from ir_testing import check_model, op_types, rel_err, run_ort


def _exported_rms_norm(tmp_path, c: int = 64) -> Path:
    """RMSNorm as the dynamo exporter writes it (Pow, ReduceMean, Add, Sqrt, Reciprocal, Mul, Mul)."""
    import torch

    class RMSNorm(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.g = torch.nn.Parameter(torch.linspace(0.5, 1.5, c))

        def forward(self, x):
            return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6) * self.g

    path = tmp_path / "rms.onnx"
    torch.onnx.export(RMSNorm(), (torch.randn(2, 5, c),), str(path), dynamo=True, opset_version=18, external_data=False)
    return path


def _lone_simplified_norm(opset: int, x_type=onnx.TensorProto.FLOAT, stash: int = 1) -> ir.Model:
    """y = SimplifiedLayerNormalization(x, g): the default-domain op ORT's fusions write."""
    g = onnx.numpy_helper.from_array(np.linspace(0.5, 1.5, 16).astype(np.float32), "g")
    node = helper.make_node("SimplifiedLayerNormalization", ["x", "g"], ["y"], axis=-1, epsilon=1e-6, stash_type=stash)
    graph = helper.make_graph([node], "norm", [helper.make_tensor_value_info("x", x_type, [2, 3, 16])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [2, 3, 16])], [g])
    return ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)]))


def _rms(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float32)
    return x / np.sqrt((x * x).mean(-1, keepdims=True) + 1e-6) * np.linspace(0.5, 1.5, 16).astype(np.float32)


def test_a_lone_rms_norm_is_fused_then_written_as_standard_onnx_exactly(tmp_path):
    """RMSNorm not after a residual Add: fused, then rewritten back into ops onnx.checker knows
    (the primitive form below opset 23), and exact against the export."""
    path = _exported_rms_norm(tmp_path)
    x = np.random.default_rng(1).standard_normal((2, 5, 64)).astype(np.float32)
    name = ir.load(str(path)).graph.inputs[0].name
    expected = run_ort(ir.load(str(path)), {name: x})[0]
    model = ir.load(str(path))
    fusing = FuseOrtKernels()
    fusing(model)
    assert fusing.fusions == {"rms_normalization": 1, "rms_normalization_standard": 1}
    assert "SimplifiedLayerNormalization" not in op_types(model)
    check_model(model)
    assert rel_err(run_ort(model, {name: x})[0], expected) < 1e-5


@pytest.mark.parametrize("opset, ops", [(23, ["RMSNormalization"]),
                                        (18, sorted(["Mul", "Constant", "ReduceMean", "Constant", "Add", "Sqrt",
                                                     "Reciprocal", "Mul", "Mul"]))])
def test_the_schema_less_norm_becomes_rms_normalization_from_opset_23_else_primitives(opset, ops):
    model = _lone_simplified_norm(opset)
    x = np.random.default_rng(2).standard_normal((2, 3, 16)).astype(np.float32)
    assert FuseOrtKernels()(model).modified
    assert op_types(model) == ops
    check_model(model)
    assert rel_err(run_ort(model, {"x": x})[0], _rms(x)) < 1e-5


def test_a_half_precision_norm_is_computed_in_its_stash_type():
    model = _lone_simplified_norm(18, x_type=onnx.TensorProto.FLOAT16)
    x = np.random.default_rng(3).standard_normal((2, 3, 16)).astype(np.float16)
    FuseOrtKernels()(model)
    assert op_types(model).count("Cast") == 1 and "SimplifiedLayerNormalization" not in op_types(model)
    check_model(model)
    assert rel_err(run_ort(model, {"x": x})[0], _rms(x)) < 1e-3  # the fp16 input's own rounding


def test_a_norm_over_more_than_the_last_axis_is_left_to_ort():
    model = _lone_simplified_norm(18)
    next(iter(model.graph)).attributes["axis"] = ir.AttrInt64("axis", 1)
    FuseOrtKernels()(model)
    assert op_types(model) == ["SimplifiedLayerNormalization"]


def test_a_graph_without_patterns_is_not_modified():
    from ir_testing import linear_graph

    model, _ = linear_graph()
    before = op_types(model)
    assert not FuseOrtKernels()(model).modified and op_types(model) == before
