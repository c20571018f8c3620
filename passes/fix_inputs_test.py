import functools

import numpy as np
import onnx_ir as ir
import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.passes.find_layer_roles import find_layer_roles
from qvla_compiler.passes.fix_inputs import FixInputsPass, buffer_without, check_on_buffer, parse_fixed_inputs
from ir_testing import check_model, op_types, rel_err, run_ort

E, K, N = 4, 16, 32


def _graph_with_embodiment(x_shape, opset: int = 18, emb_dim="B"):
    x = ir.Value(name="x", shape=ir.Shape(x_shape), type=ir.TensorType(ir.DataType.FLOAT))
    emb = ir.Value(name="embodiment", shape=ir.Shape([emb_dim]), type=ir.TensorType(ir.DataType.INT64))
    return ir.Graph([x, emb], [], nodes=[], opset_imports={"": opset}, name="g"), x, emb


def _initializer(graph: ir.Graph, name: str, array: np.ndarray) -> ir.Value:
    v = ir.Value(name=name, shape=ir.Shape(array.shape), type=ir.TensorType(ir.DataType.FLOAT),
                 const_value=ir.tensor(array.astype(np.float32), name=name))
    graph.register_initializer(v)
    return v


def _model(graph: ir.Graph, nodes, y_shape) -> ir.Model:
    """The graph with `nodes`, the last one's output as y."""
    graph.extend(nodes)
    y = nodes[-1].outputs[0]
    y.name, y.dtype, y.shape = "y", ir.DataType.FLOAT, ir.Shape(y_shape)
    graph.outputs.append(y)
    return ir.Model(graph, ir_version=10)


def _embodiment_mlp() -> ir.Model:
    """x (B, T, K) + down(relu(x @ Gather(W_up[E, K, N], embodiment))): the up projection's weight
    is picked per sample by the embodiment id, as GR00T N1.5's per-embodiment layers are."""
    rng = np.random.default_rng(0)
    graph, x, emb = _graph_with_embodiment(["B", 5, K])
    const = functools.partial(_initializer, graph)
    w_all, w_down = const("W_up_all", rng.standard_normal((E, K, N)) / 4), const("W_down", rng.standard_normal((N, K)) / 6)
    gather = ir.node("Gather", [w_all, emb], {"axis": 0}, name="pick")
    up = ir.node("MatMul", [x, gather.outputs[0]], name="up")
    act = ir.node("Relu", [up.outputs[0]], name="act")
    down = ir.node("MatMul", [act.outputs[0], w_down], name="down")
    out = ir.node("Add", [x, down.outputs[0]], name="residual")
    return _model(graph, [gather, up, act, down, out], x.shape)


def test_a_fixed_embodiment_makes_the_gathered_weight_an_ordinary_linear():
    model = _embodiment_mlp()
    x = np.random.default_rng(1).standard_normal((3, 5, K)).astype(np.float32)
    ref = run_ort(model, {"x": x, "embodiment": np.full(3, 2, np.int64)})[0]
    assert [l.name for l in find_layer_roles(model, [("*", "mlp")], noise_input="x")] == ["down"]  # up: no weight
    values = parse_fixed_inputs(["embodiment=2"], model)
    fold = FixInputsPass(values)
    assert fold(model).modified
    assert [v.name for v in model.graph.inputs] == ["x"] and "W_up_all" not in model.graph.initializers
    assert op_types(model) == ["Add", "MatMul", "MatMul", "Relu"] and fold.squeezed == 1
    check_model(model)
    assert rel_err(run_ort(model, {"x": x})[0], ref) < 1e-6  # exact: the same weights, gathered once
    roles = {l.name: l.role for l in find_layer_roles(model, noise_input="x")}
    assert roles == {"up": "mlp", "down": "mlp"}


def test_the_buffer_must_hold_the_fixed_value_and_the_fold_is_checked_on_it():
    model = _embodiment_mlp()
    x = np.random.default_rng(2).standard_normal((4, 5, K)).astype(np.float32)
    buf = CalibrationBuffer({"x": x, "embodiment": np.full(4, 1, np.int64)})
    values = parse_fixed_inputs(["embodiment=1"], model)
    original = model.clone()
    FixInputsPass(values)(model)
    rest = buffer_without(buf, values)
    assert set(rest.arrays) == {"x"}
    check_on_buffer(original, model, rest, values)  # passes: the fold is exact
    with pytest.raises(QvlaInputError, match="holds other values of embodiment"):
        buffer_without(CalibrationBuffer({"x": x, "embodiment": np.arange(4)}), values)
    wrong = parse_fixed_inputs(["embodiment=3"], original)  # a fold for another value than the buffer's
    with pytest.raises(QvlaInputError, match="changed output y"):
        check_on_buffer(original, model, rest, wrong)


def _tokens_expanded_to_the_embodiments_batch(opset: int, emb_dim="B") -> ir.Model:
    """y = Concat(x @ Gather(W_all, embodiment), Expand(T, [Shape(embodiment), 2, N]), axis=1): the
    batch of the expanded tokens is read off the embodiment input, as GR00T's export does."""
    rng = np.random.default_rng(3)
    graph, x, emb = _graph_with_embodiment(["B", 1, K], opset, emb_dim)
    w_all, t = _initializer(graph, "W_all", rng.standard_normal((E, K, N))), _initializer(graph, "T", rng.standard_normal((1, 2, N)))
    w = ir.node("Gather", [w_all, emb], {"axis": 0}, name="pick")
    mm = ir.node("MatMul", [x, w.outputs[0]], name="proj")
    batch = ir.node("Shape", [emb], name="batch")
    rest = ir.node("Constant", [], {"value": ir.tensor(np.array([2, N], np.int64))}, name="rest")
    shape = ir.node("Concat", [batch.outputs[0], rest.outputs[0]], {"axis": 0}, name="shape")
    tokens = ir.node("Expand", [t, shape.outputs[0]], name="tokens")
    out = ir.node("Concat", [mm.outputs[0], tokens.outputs[0]], {"axis": 1}, name="cat")
    return _model(graph, [w, mm, batch, rest, shape, tokens, out], ["B", 3, N])


@pytest.mark.parametrize("opset", [13, 18, 21])  # Shape's start/end exist from opset 15
def test_a_batch_read_off_the_fixed_input_is_read_off_another_input_of_that_batch(opset):
    model = _tokens_expanded_to_the_embodiments_batch(opset)
    x = np.random.default_rng(4).standard_normal((3, 1, K)).astype(np.float32)
    ref = run_ort(model, {"x": x, "embodiment": np.full(3, 2, np.int64)})[0]
    fold = FixInputsPass(parse_fixed_inputs(["embodiment=2"], model))
    fold(model)
    assert fold.shapes_redirected == 1 and fold.squeezed == 1 and "W_all" not in model.graph.initializers
    assert [n.inputs[0].name for n in model.graph if n.op_type == "Shape"] == ["x"]
    check_model(model)
    for batch in (1, 3):  # the folded model runs at any batch, with the original's outputs
        assert rel_err(run_ort(model, {"x": x[:batch]})[0], ref[:batch]) < 1e-6


def test_a_batch_no_other_input_carries_is_left_to_the_constant():
    model = _tokens_expanded_to_the_embodiments_batch(18, emb_dim="E")  # x's batch is another dim
    fold = FixInputsPass(parse_fixed_inputs(["embodiment=2"], model))
    fold(model)
    assert fold.shapes_redirected == 0 and not any(n.op_type == "Shape" for n in model.graph)


@pytest.mark.parametrize("item,match", [("embodiment", "expects NAME=VALUE"), ("robot=1", "not an input"),
                                        ("embodiment=a", "not a comma-separated"), ("x=1,2", "value\\(s\\) for an input")])
def test_bad_fix_input_is_one_line(item, match):
    with pytest.raises(QvlaInputError, match=match) as err:
        parse_fixed_inputs([item], _embodiment_mlp())
    assert "\n" not in str(err.value)


def test_qvla_compile_fix_input_quantizes_the_gathered_linear(tmp_path, capsys):
    import json

    from qvla_compiler.cli import main

    src, buf, out, report = (tmp_path / n for n in ("m.onnx", "b.npz", "o.onnx", "r.json"))
    ir.save(_embodiment_mlp(), src)
    x = np.random.default_rng(3).standard_normal((8, 5, K)).astype(np.float32)
    np.savez(buf, x=x, embodiment=np.full(8, 2, np.int64))
    argv = [str(src), "--calib", str(buf), "-o", str(out), "--report", str(report), "--layout", "all",
            "--noise-input", "x", "--bits", "w8a8"]
    assert main(argv + ["--fix-input", "embodiment=2"]) == 0
    r = json.loads(report.read_text())
    assert r["fixed_inputs"]["values"] == {"embodiment": [2]}
    assert r["census"]["selected"] == r["census"]["on_integer_kernel"] == 2
    ref = run_ort(ir.load(str(src)), {"x": x, "embodiment": np.full(8, 2, np.int64)})[0]
    assert rel_err(run_ort(ir.load(str(out)), {"x": x}, optimize=True)[0], ref) < 0.05
    capsys.readouterr()
    out.unlink()
    assert main(argv + ["--fix-input", "embodiment=1"]) == 2  # the buffer was recorded for embodiment 2
    err = capsys.readouterr().err
    assert "holds other values of embodiment" in err and err.count("\n") == 1 and not out.exists()


def _reshaped_by_a_rank2_fixed_input(read: str, opset: int) -> ir.Model:
    """y = Reshape(x, [n, -1]) with n read off a fixed input of shape (B, 2): Shape(mask)[0:1]
    (Shape's start/end from opset 15, Shape + Gather before), or Size(mask) / 2, as exporters write
    `mask.shape[0]` and `mask.numel() // 2`."""
    graph = ir.Graph([], [], nodes=[], opset_imports={"": opset}, name="g")
    x = ir.Value(name="x", shape=ir.Shape(["B", K]), type=ir.TensorType(ir.DataType.FLOAT))
    mask = ir.Value(name="mask", shape=ir.Shape(["B", 2]), type=ir.TensorType(ir.DataType.INT64))
    graph.inputs.extend([x, mask])
    minus_one = ir.node("Constant", [], {"value": ir.tensor(np.array([-1], np.int64))}, name="minus_one")
    if read == "Shape" and opset >= 15:
        nodes = [ir.node("Shape", [mask], {"start": 0, "end": -1}, name="batch")]
    elif read == "Shape":
        shape = ir.node("Shape", [mask], name="shape_of")
        first = ir.node("Constant", [], {"value": ir.tensor(np.array([0], np.int64))}, name="first")
        nodes = [shape, first, ir.node("Gather", [shape.outputs[0], first.outputs[0]], {"axis": 0}, name="batch")]
    else:
        two = ir.node("Constant", [], {"value": ir.tensor(np.array(2, np.int64))}, name="two")
        size = ir.node("Size", [mask], name="size")
        div = ir.node("Div", [size.outputs[0], two.outputs[0]], name="div")
        axes = ir.node("Constant", [], {"value": ir.tensor(np.array([0], np.int64))}, name="axes")
        nodes = [two, size, div, axes, ir.node("Unsqueeze", [div.outputs[0], axes.outputs[0]], name="batch")]
    shape = ir.node("Concat", [nodes[-1].outputs[0], minus_one.outputs[0]], {"axis": 0}, name="shape")
    out = ir.node("Reshape", [x, shape.outputs[0]], name="reshape")
    return _model(graph, [minus_one, *nodes, shape, out], ["B", K])


@pytest.mark.parametrize("opset", [13, 18, 21])
@pytest.mark.parametrize("read", ["Shape", "Size"])
def test_a_rank2_fixed_input_read_by_shape_or_size_keeps_the_batch(read, opset):
    model = _reshaped_by_a_rank2_fixed_input(read, opset)
    values = parse_fixed_inputs(["mask=1,0"], model)
    assert values["mask"].shape == (1, 2)
    fold = FixInputsPass(values)
    fold(model)
    assert fold.shapes_redirected == 1 and [v.name for v in model.graph.inputs] == ["x"]
    check_model(model)
    x = np.random.default_rng(5).standard_normal((3, K)).astype(np.float32)
    for batch in (1, 3):
        assert run_ort(model, {"x": x[:batch]})[0].shape == (batch, K)


def test_a_fold_that_freezes_the_batch_is_one_line_not_a_runtime_error():
    """Concat(x, mask) on the feature axis: the fixed mask is a batch of one, which no read of the
    batch size can repair; the check on the buffer (at two samples, even from a one-sample buffer)
    says so in one line."""
    graph = ir.Graph([], [], nodes=[], opset_imports={"": 18}, name="g")
    x = ir.Value(name="x", shape=ir.Shape(["B", K]), type=ir.TensorType(ir.DataType.FLOAT))
    mask = ir.Value(name="mask", shape=ir.Shape(["B", 2]), type=ir.TensorType(ir.DataType.FLOAT))
    graph.inputs.extend([x, mask])
    model = _model(graph, [ir.node("Concat", [x, mask], {"axis": 1}, name="cat")], ["B", K + 2])
    values = parse_fixed_inputs(["mask=1,0"], model)
    original = model.clone()
    FixInputsPass(values)(model)
    buf = CalibrationBuffer({"x": np.ones((1, K), np.float32), "mask": np.array([[1, 0]], np.float32)})
    with pytest.raises(QvlaInputError, match="does not run at a batch of 2") as err:
        check_on_buffer(original, model, buffer_without(buf, values), values)
    assert "\n" not in str(err.value)


def test_compile_model_folds_fixed_inputs_as_the_cli_does(tmp_path, capsys):
    """FixInputs is the pipeline's first pass: the Python API and the CLI write the same bytes,
    through the pipeline and through the mixed-precision search above it."""
    from test_pipeline import cli_and_api_bytes

    src, buf = tmp_path / "m.onnx", tmp_path / "b.npz"
    ir.save(_embodiment_mlp(), src)
    x = np.random.default_rng(3).standard_normal((8, 5, K)).astype(np.float32)
    np.savez(buf, x=x, embodiment=np.full(8, 2, np.int64))
    argv = ["--layout", "all", "--noise-input", "x", "--bits", "w8a8", "--fix-input", "embodiment=2"]
    for extra in ([], ["--keep-float", "1"]):
        cli, api = cli_and_api_bytes(tmp_path, src, buf, argv + extra)
        assert cli == api
    assert "fixed embodiment=[2]: " in capsys.readouterr().out
