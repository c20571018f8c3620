"""qvla_compiler.core.probes: sessions share nothing with the IR but files, and change no value."""

import gc
import os

import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.core import probes
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.model_io import load_model

BASIC = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
K, N = 64, 48


def _steps_model(steps: int = 3, quantized: bool = False, seed: int = 0) -> ir.Model:
    """x (B, K) -> `steps` linears sharing one weight (plain or int8 DQ), each step adding to a running sum."""
    rng = np.random.default_rng(seed)
    x = ir.Value(name="x", shape=ir.Shape(["B", K]), type=ir.TensorType(ir.DataType.FLOAT))
    graph = ir.Graph([x], [], nodes=[], opset_imports={"": 21}, name="steps")

    def initializer(name, array):
        v = ir.Value(name=name, shape=ir.Shape(array.shape),
                     type=ir.TensorType(ir.DataType.from_numpy(array.dtype)), const_value=ir.tensor(array, name=name))
        graph.register_initializer(v)
        return v

    def append(op, inputs, name, attributes=None):
        node = ir.node(op, inputs, attributes, name=name)
        node.outputs[0].name = name
        graph.append(node)
        return node.outputs[0]

    h = append("MatMul", [x, initializer("P", (rng.standard_normal((K, K)) / 8).astype(np.float32))], "proj")
    if quantized:
        wq = initializer("W_q", rng.integers(-127, 128, (K, K), dtype=np.int8))
        weight = append("DequantizeLinear", [wq, initializer("W_scale", np.full(K, 0.01, np.float32))], "W_dq", {"axis": 1})
    else:
        weight = initializer("W", (rng.standard_normal((K, K)) / 8).astype(np.float32))
    for s in range(steps):
        h = append("Add", [h, append("MatMul", [h, weight], f"step{s}")], f"sum{s}")
    y = append("MatMul", [h, initializer("head", (rng.standard_normal((K, N)) / 8).astype(np.float32))], "y")
    y.dtype, y.shape = ir.DataType.FLOAT, ir.Shape(["B", N])
    graph.outputs.append(y)
    return ir.Model(graph, ir_version=10)


def _plain_session(model: ir.Model, outputs=()) -> ort.InferenceSession:
    """The reference: ORT on the serialized proto, no file backing, no reordering."""
    clone = model.clone()
    by_name = {v.name: v for n in clone.graph for v in n.outputs}
    clone.graph.outputs.extend(by_name[o] for o in outputs)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = BASIC
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(ir.serde.serialize_model(clone).SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def _feeds(seed=1, batch=5):
    return {"x": np.random.default_rng(seed).standard_normal((batch, K)).astype(np.float32)}


def test_session_is_bit_identical_to_ort_on_the_proto_and_model_is_unchanged():
    for quantized in (False, True):
        model = _steps_model(quantized=quantized)
        before = {n: v.const_value.numpy().copy() for n, v in model.graph.initializers.items()}
        ops = [n.op_type for n in model.graph]
        reference = _plain_session(model).run(None, _feeds())[0]
        session = probes.make_session(model, threads=1, level=BASIC, extra_outputs=["sum0"])
        assert [o.name for o in session.get_outputs()] == ["y", "sum0"]
        assert np.array_equal(session.run(["y"], _feeds())[0], reference)  # same kernels and prepacking: same bits
        assert [o.name for o in model.graph.outputs] == ["y"]
        assert [n.op_type for n in model.graph] == ops
        for name, array in before.items():
            assert np.array_equal(model.graph.initializers[name].const_value.numpy(), array)


def test_big_weights_are_read_from_files_that_go_with_them():
    model = _steps_model()
    values = {n: v.const_value.numpy().copy() for n, v in model.graph.initializers.items()}
    probes.make_session(model, threads=1, level=BASIC)
    tensor = model.graph.initializers["W"].const_value
    piece = probes._file_slice(tensor)
    assert piece is not None and os.path.getsize(piece.file.path) >= tensor.nbytes
    assert probes.weight_file_bytes() >= tensor.nbytes
    array = tensor.numpy()
    assert not array.flags.writeable  # an in-place write would be lost: it must fail
    assert tensor.numpy() is not array  # a fresh read each time: nothing stays resident
    for name, expected in values.items():
        assert np.array_equal(model.graph.initializers[name].const_value.numpy(), expected)
    path = piece.file.path
    probes.make_session(model, threads=1, level=BASIC)  # nothing new: the same file
    assert probes._file_slice(model.graph.initializers["W"].const_value) == piece
    del model, tensor, piece, array
    gc.collect()
    assert not os.path.exists(path)


def test_shared_dequantize_gets_one_copy_per_consumer_only_in_the_session():
    model = _steps_model(steps=3, quantized=True)
    view = model.clone()
    probes._dequantize_just_in_time(view.graph)
    ops = [n.op_type for n in view.graph]
    assert ops.count("DequantizeLinear") == 3
    assert ops[:3] == ["DequantizeLinear"] * 3  # constant-only nodes first
    assert all(len(list(n.outputs[0].uses())) == 1 for n in view.graph if n.op_type == "DequantizeLinear")
    assert [n.op_type for n in model.graph].count("DequantizeLinear") == 1


def test_run_with_probes_streams_each_batch_like_a_session_with_those_outputs():
    model = _steps_model(quantized=True)
    feeds = _feeds(seed=2, batch=7)
    reference = _plain_session(model, outputs=["sum1"])
    seen = []
    probes.run_with_probes(model, ["sum1", "x"], CalibrationBuffer(feeds), 3, lambda v: seen.append(dict(v)), threads=1)
    assert [v["x"].shape[0] for v in seen] == [3, 3, 1]
    for start, values in zip(range(0, 7, 3), seen):
        batch = {"x": feeds["x"][start:start + 3]}
        assert np.array_equal(values["sum1"], reference.run(["sum1"], batch)[0])
        assert np.array_equal(values["x"], batch["x"])
    assert [o.name for o in model.graph.outputs] == ["y"]


def test_external_data_input_is_read_not_written(tmp_path):
    model = _steps_model(quantized=True)
    reference = _plain_session(model).run(None, _feeds())[0]
    path = tmp_path / "m.onnx"
    ir.save(model, path, external_data="m.onnx.data", size_threshold_bytes=0)
    stamp = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.iterdir()}
    loaded = load_model(path)
    got = probes.make_session(loaded, threads=1, level=BASIC).run(None, _feeds())[0]
    assert np.array_equal(got, reference)
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.iterdir()} == stamp


def test_sessions_are_opened_with_ort_log_silenced(capfd):
    """Every session qvla opens logs nothing itself: ORT's ERROR records (level 3) repeat a run
    failure we catch and report, so only FATAL (4) remains; a failing run prints nothing."""
    assert probes.ORT_LOG_SEVERITY == 4 and probes.session_options().log_severity_level == probes.ORT_LOG_SEVERITY
    s = ir.Value(name="s", shape=ir.Shape([2]), type=ir.TensorType(ir.DataType.INT64))
    x = ir.Value(name="x", shape=ir.Shape(["N"]), type=ir.TensorType(ir.DataType.FLOAT))
    node = ir.node("Reshape", [x, s], name="reshape")
    node.outputs[0].name, node.outputs[0].dtype = "y", ir.DataType.FLOAT
    model = ir.Model(ir.Graph([x, s], [node.outputs[0]], nodes=[node], opset_imports={"": 18}), ir_version=10)
    session = probes.make_session(model, level=BASIC)
    try:
        session.run(None, {"x": np.ones(6, np.float32), "s": np.array([4, 5], np.int64)})  # 6 values into (4, 5)
    except Exception:  # ORT's own exception types
        pass
    else:
        raise AssertionError("the reshape was to fail")
    assert capfd.readouterr().err == ""
