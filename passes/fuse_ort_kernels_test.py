from pathlib import Path

import numpy as np
import onnx_ir as ir

from qvla_compiler.passes.fuse_ort_kernels import FuseOrtKernels
from ir_testing import op_types, rel_err, run_ort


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


def test_rms_norm_becomes_one_simplified_layer_normalization_exactly(tmp_path):
    path = _exported_rms_norm(tmp_path)
    x = np.random.default_rng(1).standard_normal((2, 5, 64)).astype(np.float32)
    name = ir.load(str(path)).graph.inputs[0].name
    expected = run_ort(ir.load(str(path)), {name: x})[0]
    model = ir.load(str(path))
    fusing = FuseOrtKernels()
    assert fusing(model).modified
    assert op_types(model) == ["SimplifiedLayerNormalization"] and fusing.fusions == {"rms_normalization": 1}
    # no onnx.checker: ORT registers SimplifiedLayerNormalization in the default domain without an
    # ONNX schema (as its own transformer optimizer emits it); ORT loading and running it is the check
    assert rel_err(run_ort(model, {name: x})[0], expected) < 1e-5


def test_a_graph_without_patterns_is_not_modified():
    from ir_testing import linear_graph

    model, _ = linear_graph()
    before = op_types(model)
    assert not FuseOrtKernels()(model).modified and op_types(model) == before
