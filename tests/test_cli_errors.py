"""Bad input: one line on stderr, exit 2, no output file, input untouched."""

import hashlib
import json
import os

import numpy as np
import onnx
import onnx_ir as ir
import pytest

from qvla_compiler.cli import main
from ir_testing import linear_graph


def _digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@pytest.fixture
def model_path(tmp_path):
    model, _ = linear_graph()
    path = tmp_path / "model.onnx"
    ir.save(model, path)
    return path


def _buffer(tmp_path, **arrays):
    path = tmp_path / "buf.npz"
    np.savez(path, **arrays)
    return path


def _good_x(n=4):
    return np.random.default_rng(0).standard_normal((n, 3, 64)).astype(np.float32)


def _expect_error(capsys, argv, needle, inputs=()):
    digests = {p: _digest(p) for p in inputs}
    out = argv[argv.index("-o") + 1] if "-o" in argv else None
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    if out and out not in map(str, inputs):
        assert not os.path.exists(out)
        assert not [f for f in os.listdir(os.path.dirname(out)) if f.startswith(".qvla-")]
    for p, d in digests.items():
        assert _digest(p) == d


def test_missing_model(tmp_path, capsys):
    _expect_error(capsys, [str(tmp_path / "nope.onnx"), "-o", str(tmp_path / "o.onnx")], "not found")


def test_not_onnx(tmp_path, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_text("this is not a model")
    _expect_error(capsys, [str(bad), "-o", str(tmp_path / "o.onnx")], "not a readable ONNX model", [bad])


def test_truncated_protobuf(tmp_path, model_path, capsys):
    data = model_path.read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    _expect_error(capsys, [str(cut), "-o", str(tmp_path / "o.onnx")], "ONNX model", [cut])


def test_unsupported_opset(tmp_path, capsys):
    model, _ = linear_graph(opset=13)
    path = tmp_path / "old.onnx"
    ir.save(model, path)
    _expect_error(capsys, [str(path), "-o", str(tmp_path / "o.onnx")], "opset 13", [path])


def test_external_data_outside_model_folder(tmp_path, capsys):
    model, _ = linear_graph()
    proto = ir.serde.serialize_model(model)
    sub = tmp_path / "m"
    sub.mkdir()
    (tmp_path / "secret.bin").write_bytes(np.zeros(64 * 32, np.float32).tobytes())
    w = next(t for t in proto.graph.initializer if t.name == "W")
    w.ClearField("raw_data")
    w.data_location = onnx.TensorProto.EXTERNAL
    w.external_data.add(key="location", value="../secret.bin")
    path = sub / "model.onnx"
    onnx.save(proto, path)
    _expect_error(capsys, [str(path), "-o", str(sub / "o.onnx")], "outside the model's folder", [path])


def test_output_equals_input(model_path, tmp_path, capsys):
    buf = _buffer(tmp_path, x=_good_x())
    _expect_error(capsys, [str(model_path), "--calib", str(buf), "-o", str(model_path)], "refusing to overwrite", [model_path])


@pytest.mark.parametrize("arrays,needle", [
    ({}, "missing model input"),
    ({"x": _good_x(), "extra": np.zeros(4)}, "not model inputs"),
    ({"x": _good_x()[:, 0]}, "rank 2"),
    ({"x": _good_x().astype(np.float64)}, "dtype float64"),
    ({"x": np.full((2, 3, 64), np.nan, np.float32)}, "NaN or Inf"),
    ({"x": np.zeros((0, 3, 64), np.float32)}, "empty"),
    ({"x": np.zeros((2, 3, 65), np.float32)}, "axis 2"),
])
def test_bad_calibration_buffer(model_path, tmp_path, capsys, arrays, needle):
    buf = _buffer(tmp_path, **arrays) if arrays else _buffer(tmp_path, other=np.zeros(3))
    _expect_error(capsys, [str(model_path), "--calib", str(buf), "-o", str(tmp_path / "o.onnx")], needle, [model_path, buf])


def test_unreadable_buffer(model_path, tmp_path, capsys):
    buf = tmp_path / "buf.npz"
    buf.write_bytes(b"garbage")
    _expect_error(capsys, [str(model_path), "--calib", str(buf), "-o", str(tmp_path / "o.onnx")], "not a readable .npz")


def test_graph_without_linears(tmp_path, capsys):
    x = ir.Value(name="x", shape=ir.Shape([2, 3]), type=ir.TensorType(ir.DataType.FLOAT))
    relu = ir.node("Relu", [x], name="relu")
    relu.outputs[0].name = "y"
    relu.outputs[0].dtype = ir.DataType.FLOAT
    relu.outputs[0].shape = ir.Shape([2, 3])
    graph = ir.Graph([x], relu.outputs, nodes=[relu], opset_imports={"": 18})
    path = tmp_path / "relu.onnx"
    ir.save(ir.Model(graph, ir_version=10), path)
    buf = _buffer(tmp_path, x=np.zeros((2, 3), np.float32))
    assert main([str(path), "--calib", str(buf), "-o", str(tmp_path / "o.onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "linear" in err
    assert not (tmp_path / "o.onnx").exists()


def _mlp_policy(path, batch="B", noise=False):
    """A 5-node residual MLP. noise=False: tokens (batch, 3) -> Gather -> x (llm). noise=True: x = x_t + cond,
    two float inputs shaped like the output, so which one is the noise cannot be told from the graph."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array((rng.standard_normal(shape) * 0.2).astype(np.float32), name)
             for name, shape in (("embed", (16, 32)), ("W1", (32, 64)), ("W2", (64, 32)))]
    if noise:
        inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [batch, 3, 32]) for n in ("cond", "x_t")]
        first = helper.make_node("Add", ["x_t", "cond"], ["x"])
    else:
        inputs = [helper.make_tensor_value_info("tokens", TensorProto.INT64, [batch, 3])]
        first = helper.make_node("Gather", ["embed", "tokens"], ["x"])
    nodes = [first, helper.make_node("MatMul", ["x", "W1"], ["h"], name="fc1"), helper.make_node("Relu", ["h"], ["a"]),
             helper.make_node("MatMul", ["a", "W2"], ["m"], name="fc2"), helper.make_node("Add", ["x", "m"], ["y"])]
    graph = helper.make_graph(nodes, "mlp", inputs, [helper.make_tensor_value_info("y", TensorProto.FLOAT, [batch, 3, 32])],
                              inits)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10), path)
    return path


def test_fixed_batch_model_calibrates_at_its_batch(tmp_path, capsys):
    model = _mlp_policy(tmp_path / "b1.onnx", batch=1)
    buf = _buffer(tmp_path, tokens=np.random.default_rng(0).integers(0, 16, (5, 3)))
    out = tmp_path / "o.onnx"
    assert main([str(model), "--calib", str(buf), "-o", str(out), "--bits", "w8a8"]) == 0  # default calib batch 8
    assert "fixed at 1" in capsys.readouterr().out and out.exists()


def test_fixed_batch_needs_a_multiple_of_it(tmp_path, capsys):
    model = _mlp_policy(tmp_path / "b2.onnx", batch=2)
    buf = _buffer(tmp_path, tokens=np.zeros((3, 3), np.int64))
    _expect_error(capsys, [str(model), "--calib", str(buf), "-o", str(tmp_path / "o.onnx")], "multiple of 2", [model, buf])


def test_noise_input_is_named_when_the_graph_cannot_tell(tmp_path, capsys):
    model = _mlp_policy(tmp_path / "dit.onnx", noise=True)
    rng = np.random.default_rng(0)
    buf = _buffer(tmp_path, cond=rng.standard_normal((4, 3, 32)).astype(np.float32),
                  x_t=rng.standard_normal((4, 3, 32)).astype(np.float32))
    out, report = tmp_path / "o.onnx", tmp_path / "r.json"
    argv = [str(model), "--calib", str(buf), "-o", str(out), "--bits", "w8a8"]
    _expect_error(capsys, argv, "name it with --noise-input NAME", [model, buf])
    _expect_error(capsys, argv + ["--noise-input", "noise"], "'noise' is not a graph input", [model, buf])
    assert main(argv + ["--noise-input", "x_t", "--report", str(report)]) == 0 and out.exists()
    layers = json.loads(report.read_text())["layers"]
    assert {(l["name"], l["role"], l["region"], l["quantized"]) for l in layers} == {
        ("fc1", "mlp", "action", True), ("fc2", "mlp", "action", True)}


@pytest.mark.parametrize("value", ["nan", "-1", "0", "inf"])
def test_calib_max_mb_must_be_a_positive_number(tmp_path, capsys, model_path, value):
    buf = _buffer(tmp_path, x=_good_x())
    _expect_error(capsys, [str(model_path), "--calib", str(buf), "--calib-max-mb", value, "-o", str(tmp_path / "o.onnx")],
                  "--calib-max-mb", [model_path, buf])


def test_a_buffer_over_calib_max_mb_is_refused_before_it_is_read(tmp_path, capsys, model_path):
    buf = _buffer(tmp_path, x=np.zeros((4096, 3, 64), np.float32))  # 3 MiB of arrays
    _expect_error(capsys, [str(model_path), "--calib", str(buf), "--calib-max-mb", "1", "-o", str(tmp_path / "o.onnx")],
                  "buf.npz", [model_path, buf])


@pytest.fixture
def block_path(tmp_path):
    from ir_testing import block_model

    path = tmp_path / "block.onnx"
    ir.save(block_model(), path)
    buf = tmp_path / "ids.npz"
    np.savez(buf, ids=np.random.default_rng(0).integers(0, 16, (8, 5)).astype(np.int64))
    return path, buf


@pytest.mark.parametrize("case", ["companion-dir", "name-too-long", "symlink-loop", "nul-byte"])
def test_every_output_is_checked_before_the_work(tmp_path, capsys, block_path, case):
    model, buf = block_path
    out, needle = tmp_path / "o.onnx", None
    if case == "companion-dir":
        (tmp_path / "o.onnx.data").mkdir()
        needle = "o.onnx.data is an existing directory"
    elif case == "name-too-long":
        out, needle = tmp_path / ("a" * 240 + ".onnx"), "this file system allows"
    elif case == "symlink-loop":
        os.symlink(tmp_path / "l1", tmp_path / "l2")
        os.symlink(tmp_path / "l2", tmp_path / "l1")
        out, needle = tmp_path / "l1", "a symlink loop"
    else:
        out, needle = str(tmp_path / "o\0.onnx"), "NUL byte"
    report = tmp_path / "r.json"
    _expect_error(capsys, [str(model), "--calib", str(buf), "-o", str(out), "--report", str(report)], needle, [model, buf])
    assert not report.exists()  # nothing of a compile that is refused


@pytest.mark.parametrize("option,value", [("--error-budget", "nan"), ("--smooth", "inf"), ("--gptq-damp", "nan"),
                                          ("--fix-input", "ids=nan"), ("--fix-input", "ids=1.5")])
def test_non_finite_and_ill_typed_numbers_are_refused(tmp_path, capsys, block_path, option, value):
    model, buf = block_path
    _expect_error(capsys, [str(model), "--calib", str(buf), option, value, "-o", str(tmp_path / "o.onnx")],
                  option.lstrip("-").replace("-", "_") if option != "--fix-input" else "--fix-input ids", [model, buf])


def test_a_file_size_limit_is_exit_2_naming_the_path_and_leaves_nothing(tmp_path, block_path):
    import resource
    import subprocess
    import sys

    model, buf = block_path
    out = tmp_path / "o.onnx"
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))  # noqa: E731
    run = subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(model), "--calib", str(buf), "-o", str(out),
                          "--no-fuse"], capture_output=True, text=True, preexec_fn=limit, timeout=300)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1 and "File too large" in lines[0] and "/" in lines[0], run.stderr
    assert not out.exists() and not [f for f in os.listdir(tmp_path) if f.startswith(".")]


def test_an_overflowing_buffer_names_the_input_not_a_later_stage(tmp_path, capsys):
    model, _ = linear_graph()
    path = tmp_path / "m.onnx"
    ir.save(model, path)
    buf = _buffer(tmp_path, x=np.full((4, 3, 64), np.finfo(np.float32).max, np.float32))
    _expect_error(capsys, [str(path), "--calib", str(buf), "--role-override", "*=mlp", "-o", str(tmp_path / "o.onnx")],
                  "its largest input value is 3.4e+38 in 'x'", [path, buf])


def test_a_closed_stdout_reader_is_no_internal_error(block_path):
    """`qvla-compile --explain | head`: the reader may be gone before the table is written."""
    import subprocess
    import sys

    model, _ = block_path
    read, write = os.pipe()
    os.close(read)
    try:
        run = subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(model), "--explain"], stdout=write,
                             stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(write)
    assert run.returncode == 141 and run.stderr == "", run.stderr


def test_an_op_onnx_runtime_does_not_have_is_refused_before_the_work(tmp_path, capsys, block_path):
    from onnx import TensorProto, helper

    model, buf = block_path
    proto = onnx.load(model)
    proto.graph.node.append(helper.make_node("Foo", ["lm_head"], ["extra"], domain="my.custom", name="foo"))
    proto.graph.output.append(helper.make_tensor_value_info("extra", TensorProto.FLOAT, None))
    proto.opset_import.append(helper.make_opsetid("my.custom", 1))
    custom = tmp_path / "custom.onnx"
    onnx.save(proto, custom)
    _expect_error(capsys, [str(custom), "--calib", str(buf), "-o", str(tmp_path / "o.onnx")],
                  "op 'Foo' of domain 'my.custom', which ONNX Runtime's CPU provider does not have", [custom, buf])


@pytest.mark.parametrize("value,needle", [("auto", "would depend on the machine that compiles"),
                                          ("avx3", "cpu must be one of generic, avx2")])
def test_a_cpu_class_that_is_not_one_says_why_in_one_line(tmp_path, capsys, model_path, value, needle):
    """--cpu auto is refused with the reason (the bytes would follow the build machine), not argparse's
    generic "invalid choice"."""
    _expect_error(capsys, [str(model_path), "--cpu", value, "-o", str(tmp_path / "o.onnx")], needle, [model_path])
