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
                                                     "Reciprocal", "Mul", "Mul"])),
                                        # ReduceMean's axes an attribute, not an input
                                        (17, sorted(["Mul", "ReduceMean", "Constant", "Add", "Sqrt", "Reciprocal",
                                                     "Mul", "Mul"]))])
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


W_FED = np.random.default_rng(8).standard_normal((8, 8)).astype(np.float32)


def _reshaped_gemm(trans_b: int = 1, weight_fed: bool = False) -> ir.Model:
    """x (2, 3, 8) -> Reshape (6, 8) -> Gemm(W, b, transB) -> Reshape (2, 3, 8): a torchscript linear
    (`weight_fed`: W a graph input, so no constant to transpose in place)."""
    rng = np.random.default_rng(4)
    w = rng.standard_normal((8, 8)).astype(np.float32)
    inits = [*([] if weight_fed else [onnx.numpy_helper.from_array(w, "w")]),
             onnx.numpy_helper.from_array(rng.standard_normal(8).astype(np.float32), "b"),
             onnx.numpy_helper.from_array(np.array([6, 8], np.int64), "flat"),
             onnx.numpy_helper.from_array(np.array([2, 3, 8], np.int64), "back")]
    nodes = [helper.make_node("Reshape", ["x", "flat"], ["x2"]),
             helper.make_node("Gemm", ["x2", "w", "b"], ["y2"], alpha=1.0, beta=1.0, transB=trans_b),
             helper.make_node("Reshape", ["y2", "back"], ["y"])]
    inputs = [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [2, 3, 8])]
    inputs += [helper.make_tensor_value_info("w", onnx.TensorProto.FLOAT, [8, 8])] if weight_fed else []
    graph = helper.make_graph(nodes, "gemm", inputs,
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [2, 3, 8])], inits)
    return ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]))


@pytest.mark.parametrize("trans_b", [1, 0])
def test_a_reshaped_gemm_with_a_transposed_weight_stays_exact(trans_b, monkeypatch):
    """optimize_for_ort turns Reshape-Gemm-Reshape into MatMul + Add without reading transB; the
    pass transposes the weight first. Without that the square W would silently be used untransposed."""
    import qvla_compiler.passes.fuse_ort_kernels as fuse

    x = np.random.default_rng(5).standard_normal((2, 3, 8)).astype(np.float32)
    expected = run_ort(_reshaped_gemm(trans_b), {"x": x})[0]
    model = _reshaped_gemm(trans_b)
    FuseOrtKernels()(model)
    assert "Gemm" not in op_types(model) and "MatMul" in op_types(model)
    assert rel_err(run_ort(model, {"x": x})[0], expected) < 1e-5
    if trans_b:  # the guard is what keeps it exact
        monkeypatch.setattr(fuse, "untranspose_reshaped_gemms", lambda graph: 0)
        unguarded = _reshaped_gemm(trans_b)
        FuseOrtKernels()(unguarded)
        assert rel_err(run_ort(unguarded, {"x": x})[0], expected) > 0.1


def test_a_small_int4_weight_stays_4bit_behind_its_cast(monkeypatch):
    """The optimizer inside optimize_for_ort folds Cast(INT4 initializer) into an INT8 initializer,
    doubling the weight's bytes in the file; the pass puts the 4-bit storage and its Cast back."""
    import qvla_compiler.passes.fuse_ort_kernels as fuse

    w = np.random.default_rng(6).integers(-8, 8, (16, 8)).astype(np.int8)
    x = np.random.default_rng(7).integers(0, 255, (3, 16)).astype(np.uint8)

    def model() -> ir.Model:
        graph = ir.Graph([], [], nodes=[], opset_imports={"": 21}, name="int4")
        xv = ir.Value(name="x", shape=ir.Shape([3, 16]), type=ir.TensorType(ir.DataType.UINT8))
        wv = ir.Value(name="w_q4", shape=ir.Shape([16, 8]), type=ir.TensorType(ir.DataType.INT4),
                      const_value=ir.Tensor(w, dtype=ir.DataType.INT4, name="w_q4"))
        graph.inputs.append(xv)
        graph.register_initializer(wv)
        cast = ir.node("Cast", [wv], attributes={"to": ir.DataType.INT8})
        cast.outputs[0].name = "w"
        matmul = ir.node("MatMulInteger", [xv, cast.outputs[0]])
        matmul.outputs[0].name, matmul.outputs[0].dtype = "y", ir.DataType.INT32
        graph.extend([cast, matmul])
        graph.outputs.append(matmul.outputs[0])
        return ir.Model(graph, ir_version=10)

    expected = x.astype(np.int32) @ w.astype(np.int32)
    fused = model()
    FuseOrtKernels()(fused)
    assert op_types(fused) == ["Cast", "MatMulInteger"]
    assert [v.dtype for v in fused.graph.initializers.values()] == [ir.DataType.INT4]
    assert np.array_equal(run_ort(fused, {"x": x})[0], expected)
    monkeypatch.setattr(fuse, "restore_narrow_weights", lambda graph, casts: 0)
    folded = model()
    FuseOrtKernels()(folded)
    assert [v.dtype for v in folded.graph.initializers.values()] == [ir.DataType.INT8]  # what the restore undoes


def test_a_reshaped_gemm_whose_weight_is_no_constant_gets_a_transpose_node():
    x = np.random.default_rng(9).standard_normal((2, 3, 8)).astype(np.float32)
    feeds = {"x": x, "w": W_FED}
    expected = run_ort(_reshaped_gemm(1, weight_fed=True), feeds)[0]
    model = _reshaped_gemm(1, weight_fed=True)
    FuseOrtKernels()(model)
    assert "Transpose" in op_types(model)  # transB taken out through a node, whatever the rule then does
    assert rel_err(run_ort(model, feeds)[0], expected) < 1e-5


def _exported_shared_rope(tmp_path) -> Path:
    """Two RoPE sites reading one inv_freq, as a VLA's prefix and action suffix do: positions are
    inputs, the suffix's start where the prefix's end (HF's rotary: cos/sin of positions x inv_freq)."""
    import torch

    class SharedRope(torch.nn.Module):
        def __init__(self, d: int = 16):
            super().__init__()
            self.register_buffer("inv_freq", 1.0 / (10000 ** (torch.arange(0, d, 2).float() / d)), persistent=False)
            self.q = torch.nn.Linear(32, 32)

        def rope(self, x, positions):
            inv = self.inv_freq[None, :, None].float().expand(positions.shape[0], -1, 1)
            freqs = (inv @ positions[:, None, :].float()).transpose(1, 2)
            emb = torch.cat((freqs, freqs), dim=-1)
            cos, sin = emb.cos().unsqueeze(1), emb.sin().unsqueeze(1)
            b, t, _ = x.shape
            x = x.view(b, t, 2, 16).transpose(1, 2)
            rotated = torch.cat((-x[..., 8:], x[..., :8]), dim=-1)
            return (x * cos + rotated * sin).transpose(1, 2).reshape(b, t, 32)

        def forward(self, prefix, suffix, prefix_pos, suffix_pos):
            return self.rope(self.q(prefix), prefix_pos), self.rope(self.q(suffix), suffix_pos)

    path = tmp_path / "rope.onnx"
    args = (torch.randn(1, 6, 32), torch.randn(1, 4, 32), torch.arange(6)[None], torch.arange(6, 10)[None])
    torch.onnx.export(SharedRope().eval(), args, str(path), dynamo=True, opset_version=21, external_data=False)
    return path


def test_rope_sites_sharing_inv_freq_each_get_a_cache_of_their_own_positions(tmp_path):
    """onnxscript's cos/sin cache fusion sized one shared cache by the prefix's positions, so the
    suffix's RotaryEmbedding failed in ORT ("position_ids value 6 ... out of range [0, 6)")."""
    path = _exported_shared_rope(tmp_path)
    rng = np.random.default_rng(0)
    feed = {"prefix": rng.standard_normal((1, 6, 32), np.float32), "suffix": rng.standard_normal((1, 4, 32), np.float32),
            "prefix_pos": np.arange(6)[None], "suffix_pos": np.arange(6, 10)[None]}
    ref = run_ort(ir.load(path), feed)
    model = ir.load(path)
    fuse = FuseOrtKernels()
    fuse(model)
    assert fuse.fusions.get("cos_sin_cache") == 2 and op_types(model).count("RotaryEmbedding") == 2
    for want, got in zip(ref, run_ort(model, feed)):
        assert rel_err(got, want) < 1e-5


def _context(feed: dict, fixed_batch: int | None = None):
    """What FuseOrtKernels reads of a compile's context: the buffer (its first sample) and the report."""
    import types

    from qvla_compiler.core.calib_buffer import CalibrationBuffer

    return types.SimpleNamespace(buffer=CalibrationBuffer(feed, fixed_batch), calibration={})


def test_fusions_that_change_the_outputs_are_dropped_with_the_reason(monkeypatch):
    """In a compile the fused graph is checked in ORT on a calibration sample against the unfused
    one: a rewriter fault (here the transB repair taken away) leaves the unfused graph, and why."""
    import qvla_compiler.passes.fuse_ort_kernels as fuse

    x = np.random.default_rng(5).standard_normal((2, 3, 8)).astype(np.float32)
    expected = run_ort(_reshaped_gemm(1), {"x": x})[0]
    monkeypatch.setattr(fuse, "untranspose_reshaped_gemms", lambda graph: 0)
    model, context = _reshaped_gemm(1), _context({"x": x}, fixed_batch=2)
    before = op_types(model)
    assert not FuseOrtKernels(context)(model).modified and op_types(model) == before
    assert "differs from the unfused graph's" in context.calibration["fusions"]["dropped"]
    assert rel_err(run_ort(model, {"x": x})[0], expected) < 1e-6
    check_model(model)


def test_a_fused_graph_ort_cannot_run_is_dropped(tmp_path, monkeypatch, capfd):
    import contextlib

    import qvla_compiler.passes.fuse_ort_kernels as fuse

    path = _exported_shared_rope(tmp_path)
    feed = {"prefix": np.ones((1, 6, 32), np.float32), "suffix": np.ones((1, 4, 32), np.float32),
            "prefix_pos": np.arange(6)[None], "suffix_pos": np.arange(6, 10)[None]}
    monkeypatch.setattr(fuse, "cos_sin_cache_per_site", contextlib.nullcontext)  # the RoPE repair taken away
    model, context = ir.load(path), _context(feed)
    capfd.readouterr()  # the export's own log
    FuseOrtKernels(context)(model)
    assert context.calibration["fusions"]["dropped"].startswith("ONNX Runtime cannot run the fused graph")
    assert capfd.readouterr().err == ""  # not ORT's own red ExecuteKernel line beside the compiler's note
    assert "RotaryEmbedding" not in op_types(model)
    for want, got in zip(run_ort(ir.load(path), feed), run_ort(model, feed)):
        assert rel_err(got, want) < 1e-6
