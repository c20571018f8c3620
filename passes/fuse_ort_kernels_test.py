from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import helper

from qvla_compiler.ir.results import FusionRecord
from qvla_compiler.passes.fuse_ort_kernels import FuseOrtKernels, FuseOrtKernelsPass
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
    fusing = FuseOrtKernelsPass()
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
    assert FuseOrtKernelsPass()(model).modified
    assert op_types(model) == ops
    check_model(model)
    assert rel_err(run_ort(model, {"x": x})[0], _rms(x)) < 1e-5


def test_a_half_precision_norm_is_computed_in_its_stash_type():
    model = _lone_simplified_norm(18, x_type=onnx.TensorProto.FLOAT16)
    x = np.random.default_rng(3).standard_normal((2, 3, 16)).astype(np.float16)
    FuseOrtKernelsPass()(model)
    assert op_types(model).count("Cast") == 1 and "SimplifiedLayerNormalization" not in op_types(model)
    check_model(model)
    assert rel_err(run_ort(model, {"x": x})[0], _rms(x)) < 1e-3  # the fp16 input's own rounding


def test_a_norm_over_more_than_the_last_axis_is_left_to_ort():
    model = _lone_simplified_norm(18)
    next(iter(model.graph)).attributes["axis"] = ir.AttrInt64("axis", 1)
    FuseOrtKernelsPass()(model)
    assert op_types(model) == ["SimplifiedLayerNormalization"]


def test_a_graph_without_patterns_is_not_modified():
    from ir_testing import linear_graph

    model, _ = linear_graph()
    before = op_types(model)
    assert not FuseOrtKernelsPass()(model).modified and op_types(model) == before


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
    FuseOrtKernelsPass()(model)
    assert "Gemm" not in op_types(model) and "MatMul" in op_types(model)
    assert rel_err(run_ort(model, {"x": x})[0], expected) < 1e-5
    if trans_b:  # the guard is what keeps it exact
        monkeypatch.setattr(fuse, "untranspose_reshaped_gemms", lambda graph: 0)
        unguarded = _reshaped_gemm(trans_b)
        FuseOrtKernelsPass()(unguarded)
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
    FuseOrtKernelsPass()(fused)
    assert op_types(fused) == ["Cast", "MatMulInteger"]
    assert [v.dtype for v in fused.graph.initializers.values()] == [ir.DataType.INT4]
    assert np.array_equal(run_ort(fused, {"x": x})[0], expected)
    monkeypatch.setattr(fuse, "restore_narrow_weights", lambda graph, casts: 0)
    folded = model()
    FuseOrtKernelsPass()(folded)
    assert [v.dtype for v in folded.graph.initializers.values()] == [ir.DataType.INT8]  # what the restore undoes


def test_a_reshaped_gemm_whose_weight_is_no_constant_gets_a_transpose_node():
    x = np.random.default_rng(9).standard_normal((2, 3, 8)).astype(np.float32)
    feeds = {"x": x, "w": W_FED}
    expected = run_ort(_reshaped_gemm(1, weight_fed=True), feeds)[0]
    model = _reshaped_gemm(1, weight_fed=True)
    FuseOrtKernelsPass()(model)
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
    fuse = FuseOrtKernelsPass()
    fuse(model)
    assert fuse.fusions.get("cos_sin_cache") == 2 and op_types(model).count("RotaryEmbedding") == 2
    for want, got in zip(ref, run_ort(model, feed)):
        assert rel_err(got, want) < 1e-5


def _results(feed: dict, fixed_batch: int | None = None):
    """What FuseOrtKernels reads of a compile: the buffer (its first sample is the check's feed)."""
    from qvla_compiler.core.calib_buffer import CalibrationBuffer
    from qvla_compiler.core.config import QuantConfig
    from ir_testing import compile_results

    return compile_results(QuantConfig(), CalibrationBuffer(feed, fixed_batch), select=False)


def test_fusions_that_change_the_outputs_are_dropped_with_the_reason(monkeypatch):
    """In a compile the fused graph is checked in ORT on a calibration sample against the unfused
    one: a rewriter fault (here the transB repair taken away) leaves the unfused graph, and why."""
    import qvla_compiler.passes.fuse_ort_kernels as fuse

    x = np.random.default_rng(5).standard_normal((2, 3, 8)).astype(np.float32)
    expected = run_ort(_reshaped_gemm(1), {"x": x})[0]
    monkeypatch.setattr(fuse, "untranspose_reshaped_gemms", lambda graph: 0)
    model, results = _reshaped_gemm(1), _results({"x": x}, fixed_batch=2)
    before = op_types(model)
    assert not FuseOrtKernels(results)(model).modified and op_types(model) == before
    assert "differs from the unfused graph's" in results[FusionRecord].entries["fusions"]["dropped"]
    assert rel_err(run_ort(model, {"x": x})[0], expected) < 1e-6
    check_model(model)


def test_a_fused_graph_ort_cannot_run_is_dropped(tmp_path, monkeypatch, capfd):
    import contextlib

    import qvla_compiler.passes.fuse_ort_kernels as fuse

    path = _exported_shared_rope(tmp_path)
    feed = {"prefix": np.ones((1, 6, 32), np.float32), "suffix": np.ones((1, 4, 32), np.float32),
            "prefix_pos": np.arange(6)[None], "suffix_pos": np.arange(6, 10)[None]}
    monkeypatch.setattr(fuse, "cos_sin_cache_per_site", contextlib.nullcontext)  # the RoPE repair taken away
    model, results = ir.load(path), _results(feed)
    capfd.readouterr()  # the export's own log
    FuseOrtKernels(results)(model)
    assert results[FusionRecord].entries["fusions"]["dropped"].startswith("ONNX Runtime cannot run the fused graph")
    assert capfd.readouterr().err == ""  # not ORT's own red ExecuteKernel line beside the compiler's note
    assert "RotaryEmbedding" not in op_types(model)
    for want, got in zip(run_ort(ir.load(path), feed), run_ort(model, feed)):
        assert rel_err(got, want) < 1e-6


# Compile time linear in the graph (issue 34): onnxscript's multi-output matcher and rule dispatch
# made linear (qvla_compiler.ir.ort_fusion_speed), the elementwise remainder held out of the
# fusions (qvla_compiler.ir.fusible_region); each gives the bytes the plain fusions give.

def _serialized(model: ir.Model) -> bytes:
    return ir.serde.serialize_model(model).SerializeToString()


def _sliced(cuts) -> ir.Model:
    """x (2, 5, 16) -> one Slice per (begin, end) along the last axis -> Relu -> an output each."""
    nodes, inits, outputs = [], [], []
    axes = onnx.numpy_helper.from_array(np.array([-1], np.int64), "axes")
    inits.append(axes)
    for i, (b, e) in enumerate(cuts):
        inits += [onnx.numpy_helper.from_array(np.array([b], np.int64), f"b{i}"),
                  onnx.numpy_helper.from_array(np.array([e], np.int64), f"e{i}")]
        nodes += [helper.make_node("Slice", ["x", f"b{i}", f"e{i}", "axes"], [f"s{i}"], name=f"slice{i}"),
                  helper.make_node("Relu", [f"s{i}"], [f"y{i}"], name=f"relu{i}")]
        outputs.append(helper.make_tensor_value_info(f"y{i}", onnx.TensorProto.FLOAT, [2, 5, e - b]))
    graph = helper.make_graph(nodes, "slices", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [2, 5, 16])],
                              outputs, inits)
    return ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]))


@pytest.mark.parametrize("cuts", [[(0, 8), (8, 16)], [(8, 16), (0, 8)], [(0, 8), (0, 4), (8, 16)],
                                  [(0, 4), (4, 16), (0, 8), (8, 16)], [(4, 16), (0, 8), (8, 16), (0, 4)]])
def test_the_linear_multi_output_matcher_rewrites_what_onnxscripts_does(cuts):
    """SlicesSplit (two Slices of one x -> Split), the optimizer's multi-output rule: same first
    match at every node, same optimized graph, whatever the order of the sibling Slices."""
    from onnxscript import optimizer
    from onnxscript.rewriter.rules.common import _basic_rules

    from qvla_compiler.ir.ort_fusion_speed import linear_pattern_matching

    rule = _basic_rules.slice_split_rule
    model = _sliced(cuts)
    upstream = [rule._matcher.match(model, model.graph, n) for n in model.graph]
    with linear_pattern_matching():
        linear = [rule._matcher.match(model, model.graph, n) for n in model.graph]
    assert [bool(m) for m in linear] == [bool(m) for m in upstream]
    assert [m.nodes for m in linear if m] == [m.nodes for m in upstream if m]
    plain, fast = _sliced(cuts), _sliced(cuts)
    optimizer.optimize(plain)
    with linear_pattern_matching():
        optimizer.optimize(fast)
    assert _serialized(fast) == _serialized(plain)
    # upstream tries the first Slice of x in graph order (the node itself, when it comes first) and stops
    # at the rule's check: it fires when the second half is sliced first
    assert ("Split" in op_types(fast)) == (cuts == [(8, 16), (0, 8)])


def test_the_linear_matcher_keeps_upstreams_order_where_a_position_has_no_bound_input():
    """A three-output pattern whose third node shares no input with the first two: its candidates
    are every node of its op, in graph order (upstream's list), and the first match is upstream's."""
    from onnxscript.rewriter import pattern as rewriter_pattern

    from qvla_compiler.ir.ort_fusion_speed import linear_pattern_matching

    def target(op, x, y):
        return op.Relu(x), op.Neg(x), op.Abs(y)

    def replacement(op, x, y):
        return op.Relu(x), op.Neg(x), op.Abs(y)

    rule = rewriter_pattern.RewriteRule(target, replacement)
    nodes = [helper.make_node("Abs", ["a"], ["a1"], name="abs0"), helper.make_node("Relu", ["x"], ["r"], name="relu"),
             helper.make_node("Abs", ["b"], ["b1"], name="abs1"), helper.make_node("Neg", ["x"], ["n"], name="neg")]
    value = lambda name: helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, [4])  # noqa: E731
    graph = helper.make_graph(nodes, "g", [value("x"), value("a"), value("b")], [value(v) for v in ("a1", "r", "b1", "n")])
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]))
    upstream = [rule._matcher.match(model, model.graph, n) for n in model.graph]
    with linear_pattern_matching():
        linear = [rule._matcher.match(model, model.graph, n) for n in model.graph]
    assert [m.nodes for m in linear if m] == [m.nodes for m in upstream if m] != []


def test_the_fusions_with_linear_matching_write_the_same_bytes(tmp_path):
    """optimize_for_ort on exported RMSNorm and shared-RoPE graphs (RoPE's halves are Slice
    siblings): the same model with the matcher and the dispatch by first op as without."""
    from onnxscript.rewriter.ort_fusions import optimize_for_ort

    from qvla_compiler.ir.ort_fusion_speed import linear_pattern_matching

    for path in (_exported_rms_norm(tmp_path), _exported_shared_rope(tmp_path)):
        plain, fast = ir.load(str(path)), ir.load(str(path))
        plain_counts = optimize_for_ort(plain)[1]
        with linear_pattern_matching():
            fast_counts = optimize_for_ort(fast)[1]
        assert fast_counts == plain_counts and any(plain_counts.values())
        assert _serialized(fast) == _serialized(plain)


def _head_and_tail(tail: int, extra: tuple[str, ...] = (), second_head: bool = False) -> ir.Model:
    """x (2, 4, 16) -> RMSNorm -> MatMul -> erf-GELU -> MatMul -> `tail` elementwise nodes (Mul, Add,
    Tanh, Relu) -> `extra` (at the end) -> y. "mul1": a Mul by 1; "relu2": Relu(Relu(.)).
    second_head: the tail's end goes through another MatMul -> erf-GELU (the region reads the
    remainder) and the tail's own end is a second output."""
    rng = np.random.default_rng(0)
    inits, nodes = [], []

    def const(name, array):
        inits.append(onnx.numpy_helper.from_array(np.asarray(array, np.float32), name))
        return name

    def node(op, inputs, name, **attrs):
        nodes.append(helper.make_node(op, inputs, [f"{name}_y"], name=name, **attrs))
        return f"{name}_y"

    ms = node("ReduceMean", [node("Mul", ["x", "x"], "sq")], "ms", axes=[-1], keepdims=1)
    h = node("Mul", ["x", node("Reciprocal", [node("Sqrt", [node("Add", [ms, const("eps", 1e-6)], "eps_add")], "sqrt")],
                              "inv")], "normed")
    h = node("Mul", [h, const("g", np.linspace(0.5, 1.5, 16))], "norm_scale")
    h = node("MatMul", [h, const("w1", rng.standard_normal((16, 32)) / 4)], "fc1")
    g = node("Erf", [node("Div", [h, const("sqrt2", np.sqrt(2.0))], "gelu_div")], "erf")
    h = node("Mul", [node("Mul", [h, node("Add", [g, const("one", 1.0)], "gelu_add")], "gelu_mul"),
                     const("half", 0.5)], "gelu")
    y = node("MatMul", [h, const("w2", rng.standard_normal((32, 16)) / 6)], "fc2")
    scalars = {"Mul": const("scale", 1.001), "Add": const("shift", 0.01)}
    for i in range(tail):
        op = ("Mul", "Add", "Tanh", "Relu")[i % 4]
        y = node(op, [y, scalars[op]] if op in scalars else [y], f"tail{i}")
    for i, kind in enumerate(extra):
        if kind == "mul1":
            y = node("Mul", [y, const("unit", 1.0)], f"mul_one{i}")
        else:
            y = node("Relu", [node("Relu", [y], f"relu_a{i}")], f"relu_b{i}")
    outputs = [y]
    if second_head:
        h = node("MatMul", [y, const("w3", rng.standard_normal((16, 16)) / 4)], "fc3")
        g = node("Erf", [node("Div", [h, "sqrt2"], "gelu2_div")], "erf2")
        outputs.insert(0, node("Mul", [node("Mul", [h, node("Add", [g, "one"], "gelu2_add")], "gelu2_mul"), "half"],
                               "gelu2"))
    graph = helper.make_graph(nodes, "head_and_tail", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [2, 4, 16])],
                              [helper.make_tensor_value_info(v, onnx.TensorProto.FLOAT, [2, 4, 16]) for v in outputs], inits)
    return ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]))


@pytest.mark.parametrize("second_head", [False, True])
def test_the_elementwise_remainder_is_held_out_and_the_fused_model_is_the_same(monkeypatch, second_head):
    from qvla_compiler.ir import fusible_region

    held, whole = _head_and_tail(600, second_head=second_head), _head_and_tail(600, second_head=second_head)
    for model in (held, whole):  # as a compile's earlier passes leave it: the remainder gets no shape inference
        ir.passes.common.ShapeInferencePass()(model)
    fusing = FuseOrtKernelsPass()
    fusing(held)
    assert fusing.fusions["gelu"] == 1 + second_head
    # tail i is i + 1 nodes from fc2 (and 600 - i from fc3)
    assert fusing.fusions["held_out"].startswith(f"{600 - (1 + second_head) * fusible_region.RADIUS} of ")
    monkeypatch.setattr(fusible_region, "MIN_OUTSIDE", 10**9)  # nothing held out: the whole graph
    plain = FuseOrtKernelsPass()
    plain(whole)
    assert "held_out" not in plain.fusions
    assert {k: v for k, v in fusing.fusions.items() if k != "held_out"} == plain.fusions
    assert _serialized(held) == _serialized(whole)


def test_a_held_out_remainder_is_left_as_it_was_and_computes_the_same():
    """What only the clean-ups would change there (a Mul by 1, Relu of Relu) stays: exact either way."""
    model = _head_and_tail(600, extra=("mul1", "relu2"))
    x = np.random.default_rng(1).standard_normal((2, 4, 16)).astype(np.float32)
    expected = run_ort(_head_and_tail(600, extra=("mul1", "relu2")), {"x": x})[0]
    fusing = FuseOrtKernelsPass()
    fusing(model)
    assert "held_out" in fusing.fusions
    assert {"mul_one0", "relu_a1", "relu_b1"} <= {n.name for n in model.graph}
    check_model(model)
    assert rel_err(run_ort(model, {"x": x})[0], expected) < 1e-5


def test_the_region_is_restored_with_unique_names_and_the_signature_it_had():
    """Inside the block: the region only, the remainder values it reads as graph inputs; a new node
    taking a name the remainder has is renamed on the way out; inputs and outputs as before."""
    from qvla_compiler.ir.fusible_region import fusible_region

    model = _head_and_tail(400)
    graph = model.graph
    inputs, outputs, count = [v.name for v in graph.inputs], [v.name for v in graph.outputs], len(graph)
    with fusible_region(model, min_outside=1) as held:
        assert 0 < held.nodes < count and len(graph) == count - held.nodes
        assert graph.outputs == [] and len(graph.inputs) == len(inputs)  # y is the remainder's; it reads none
        mm = next(n for n in graph if n.name == "fc2")
        clash = ir.node("Identity", [mm.outputs[0]], name="tail399")
        clash.outputs[0].name = "tail398_y"
        graph.append(clash)
    assert [v.name for v in graph.inputs] == inputs and [v.name for v in graph.outputs] == outputs
    assert len(graph) == count + 1
    names = [n.name for n in graph]
    values = [v.name for n in graph for v in n.outputs]
    assert len(set(names)) == len(names) and len(set(values)) == len(values)
    assert clash.name == "tail399__1" and clash.outputs[0].name == "tail398_y__1"
    check_model(model)


def test_every_fusion_pattern_holds_an_op_the_remainder_has_not():
    """fusible_region's premise, checked on the installed onnxscript: no ORT fusion pattern consists
    of plain elementwise ops alone, and RADIUS is at least twice the largest pattern."""
    import importlib
    import pkgutil

    import onnxscript.rewriter.ort_fusions as ort_fusions
    from onnxscript.rewriter import _rewrite_rule

    from qvla_compiler.ir.fusible_region import INERT_OPS, RADIUS

    rules = []
    for info in pkgutil.iter_modules(ort_fusions.__path__):
        module = importlib.import_module(f"{ort_fusions.__name__}.{info.name}")
        for obj in vars(module).values():
            if isinstance(obj, _rewrite_rule.RewriteRuleSet):
                rules += obj.rules
            elif isinstance(obj, _rewrite_rule.RewriteRule):
                rules.append(obj)
    assert len(rules) > 30
    for rule in rules:
        ops = {str(n.op) for n in rule._target_pattern._nodes}
        assert ops - INERT_OPS, f"{rule.name}: {sorted(ops)}"
        assert 2 * len(rule._target_pattern._nodes) <= RADIUS, rule.name


def _exported_attention(tmp_path, heads: int = 2, head_dim: int = 8) -> Path:
    """Self-attention as the dynamo exporter writes torch's scaled_dot_product_attention: q/k/v
    projections, the head reshapes, SDPA, the output projection."""
    import torch

    class Attention(torch.nn.Module):
        def __init__(self):
            super().__init__()
            torch.manual_seed(0)
            self.qkv = torch.nn.ModuleList(torch.nn.Linear(heads * head_dim, heads * head_dim) for _ in range(3))
            self.o = torch.nn.Linear(heads * head_dim, heads * head_dim)

        def forward(self, x):
            b, s, _ = x.shape
            q, k, v = (p(x).view(b, s, heads, head_dim).transpose(1, 2) for p in self.qkv)
            y = torch.nn.functional.scaled_dot_product_attention(q, k, v)
            return self.o(y.transpose(1, 2).reshape(b, s, heads * head_dim))

    path = tmp_path / "attention.onnx"
    torch.onnx.export(Attention(), (torch.randn(2, 5, heads * head_dim),), str(path), dynamo=True, opset_version=18,
                      external_data=False)
    return path


@pytest.mark.parametrize("kinds, fused", [(("norm", "gelu", "rotary", "attention"), True), (("norm", "gelu", "rotary"), False)])
def test_the_attention_kind_alone_decides_the_fused_attention_and_both_are_exact(tmp_path, kinds, fused):
    path = _exported_attention(tmp_path)
    x = np.random.default_rng(5).standard_normal((2, 5, 16)).astype(np.float32)
    name = ir.load(str(path)).graph.inputs[0].name
    expected = run_ort(ir.load(str(path)), {name: x})[0]
    model = ir.load(str(path))
    fusing = FuseOrtKernelsPass(kinds=kinds)
    fusing(model)
    ops = op_types(model)
    assert bool({"MultiHeadAttention", "Attention"} & set(ops)) == fused  # Attention: q/k/v packed into one
    assert (fusing.fusions.get("mha2", 0) + fusing.fusions.get("mha1", 0) > 0) == fused
    assert fused or ops.count("MatMul") == 6  # q, k, v, QK^T, PV, o: the core left to ORT's own kernels
    assert rel_err(run_ort(model, {name: x})[0], expected) < 1e-5


def test_a_kind_left_out_is_not_applied_and_the_upstream_driver_is_restored(tmp_path):
    from onnxscript.rewriter.ort_fusions import _core

    path = _exported_rms_norm(tmp_path)
    before = op_types(ir.load(str(path)))
    saved = _core.fuse_rms_normalization
    model = ir.load(str(path))
    fusing = FuseOrtKernelsPass(kinds=("gelu", "rotary", "attention"))
    fusing(model)
    assert fusing.fusions == {} and op_types(model) == before
    assert _core.fuse_rms_normalization is saved


def test_unknown_fusion_kinds_are_refused():
    from qvla_compiler.core.config import QuantConfig
    from qvla_compiler.core.errors import QvlaInputError

    with pytest.raises(QvlaInputError, match="fusions must be auto or"):
        QuantConfig(fusions="norm,mha")
    for off in (dict(fuse=False), dict(target="qdq")):  # kinds chosen for fusions that will not run
        with pytest.raises(QvlaInputError, match="--fusions chooses what --fuse applies"):
            QuantConfig(fusions="norm", **off)
    assert QuantConfig(fusions="norm").fusion_kinds == ("norm",)
    with pytest.raises(ValueError, match="unknown fusion kind"):
        FuseOrtKernelsPass(kinds=("mha",))(_lone_simplified_norm(18))


def _exported_sdpa_of_4d_inputs(tmp_path, opset: int = 18) -> Path:
    """SDPA on q/k/v given as (B, N, S, H): no projection in front, so no MultiHeadAttention pattern
    takes it, only the SDPA one (upstream then wraps it into MHA: sdpa-as-mha)."""
    import torch

    class Sdpa(torch.nn.Module):
        def forward(self, q, k, v):
            return torch.nn.functional.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(2, 5, 16)

    path = tmp_path / "sdpa.onnx"
    torch.onnx.export(Sdpa(), tuple(torch.randn(2, 2, 5, 8) for _ in range(3)), str(path), dynamo=True,
                      opset_version=opset, external_data=False)
    return path


@pytest.mark.parametrize("opset", [18, 21])
@pytest.mark.parametrize("kinds", [None, ("attention", "sdpa-as-mha")])
def test_an_sdpa_only_site_stays_unfused_unless_sdpa_as_mha_is_asked_for(tmp_path, kinds, opset):
    path = _exported_sdpa_of_4d_inputs(tmp_path, opset)
    rng = np.random.default_rng(6)
    feed = {v.name: rng.standard_normal((2, 2, 5, 8)).astype(np.float32) for v in ir.load(str(path)).graph.inputs}
    expected = run_ort(ir.load(str(path)), feed)[0]
    model = ir.load(str(path))
    fusing = FuseOrtKernelsPass(kinds=kinds) if kinds else FuseOrtKernelsPass()
    fusing(model)
    got = op_types(model)
    assert "SDPA" not in got
    if kinds:
        assert "MultiHeadAttention" in got and fusing.fusions.get("sdpa_via_mha") == 1
    else:  # the core as exported: QK^T, Softmax, PV
        assert "MultiHeadAttention" not in got and got.count("Softmax") == 1 and got.count("MatMul") == 2
        assert "attention_left_out" in fusing.fusions and "sdpa" not in fusing.fusions
    assert rel_err(run_ort(model, feed)[0], expected) < 1e-5
