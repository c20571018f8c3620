"""Bad input: one line on stderr, exit 2, no output file, input untouched."""

import hashlib
import os

import numpy as np
import onnx
import onnx_ir as ir
import pytest

from qvla_compiler.cli import main
from qvla_compiler.testing import linear_graph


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
