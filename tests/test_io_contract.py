"""The I/O contract of the qvla commands (issue 18, item 3): hostile inputs never destroy a file, never
end in a traceback. One test (or parametrized family) per probe finding 1-10; then issue 34's bounded
buffers, model + data pairs replaced whole, and leftovers of killed runs."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.cli import main as compile_main

SUCCESS = "linears quantized"  # qvla-compile's success line


def _digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def mlp_model(path, *, batch="B", vocab=16, positions=False, w2_shape=(64, 32), nan=False, external=False,
              ir_version=10):
    """tokens (batch, T) int64 -> Gather(embed (vocab, 32)) [+ Gather(pos_embed, pos (batch, T))] -> fc1 -> Relu
    -> fc2 -> residual Add -> y (batch, T, 32): a graph qvla-compile compiles (roles mlp, region llm)."""
    rng = np.random.default_rng(0)
    w2 = (rng.standard_normal(w2_shape) * 0.2).astype(np.float32)
    w1 = (rng.standard_normal((32, 64)) * 0.2).astype(np.float32)
    if nan:
        w1[3, 5] = np.nan
    inits = [numpy_helper.from_array((rng.standard_normal((vocab, 32)) * 0.2).astype(np.float32), "embed"),
             numpy_helper.from_array(w1, "W1"), numpy_helper.from_array(w2, "W2")]
    inputs = [helper.make_tensor_value_info("tokens", TensorProto.INT64, [batch, "T"])]
    nodes = [helper.make_node("Gather", ["embed", "tokens"], ["e"], name="embed_lookup")]
    x = "e"
    if positions:
        inits.append(numpy_helper.from_array((rng.standard_normal((8, 32)) * 0.2).astype(np.float32), "pos_embed"))
        inputs.append(helper.make_tensor_value_info("pos", TensorProto.INT64, [batch, "T"]))
        nodes += [helper.make_node("Gather", ["pos_embed", "pos"], ["p"], name="pos_lookup"),
                  helper.make_node("Add", ["e", "p"], ["x"], name="add_pos")]
        x = "x"
    nodes += [helper.make_node("MatMul", [x, "W1"], ["h"], name="fc1"), helper.make_node("Relu", ["h"], ["a"]),
              helper.make_node("MatMul", ["a", "W2"], ["m"], name="fc2"), helper.make_node("Add", [x, "m"], ["y"])]
    graph = helper.make_graph(nodes, "mlp", inputs, [helper.make_tensor_value_info("y", TensorProto.FLOAT, [batch, "T", 32])],
                              inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=ir_version)
    if external:
        onnx.save(model, path, save_as_external_data=True, all_tensors_to_one_file=True,
                  location=os.path.basename(path) + ".data", size_threshold=0)
    else:
        onnx.save(model, path)
    return path


def tokens(n=4, t=3, high=16, seed=0):
    return np.random.default_rng(seed).integers(0, high, (n, t)).astype(np.int64)


@pytest.fixture
def model(tmp_path):
    return mlp_model(tmp_path / "model.onnx")


@pytest.fixture
def buf(tmp_path):
    path = tmp_path / "buf.npz"
    np.savez(path, tokens=tokens())
    return path


def _refused(capsys, argv, needle, keep=()):
    """qvla-compile refuses with one line naming `needle`, before any compile work; `keep` unchanged."""
    digests = {p: _digest(p) for p in keep}
    rc = compile_main([str(a) for a in argv])
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert rc == 2, (rc, err)
    assert len(err.splitlines()) == 1 and needle in err, err
    assert err.startswith("qvla-compile: error: ")
    assert SUCCESS not in captured.out  # refused before compiling
    for p, d in digests.items():
        assert _digest(p) == d, f"{p} was modified"


# 1. --report pointing at the input model replaced the model with the JSON report.
def test_report_cannot_be_the_input_model(model, buf, tmp_path, capsys):
    _refused(capsys, [model, "--calib", buf, "-o", tmp_path / "o.onnx", "--report", model], "refusing to overwrite",
             [model, buf])
    _refused(capsys, [model, "--calib", buf, "-o", tmp_path / "o.onnx", "--plot", tmp_path / "p", "--report", model],
             "is the input model", [model, buf])
    assert not (tmp_path / "o.onnx").exists()


# 2. -o pointing at the input's external-data file overwrote the weights the input model reads.
@pytest.mark.parametrize("flag", ["-o", "--report"])
def test_outputs_cannot_be_the_input_external_data(tmp_path, buf, capsys, flag):
    model = mlp_model(tmp_path / "ext.onnx", external=True)
    data = tmp_path / "ext.onnx.data"
    assert data.exists()
    outputs = {"-o": tmp_path / "o.onnx", "--report": tmp_path / "r.json", flag: data}
    argv = [model, "--calib", buf] + [x for k, v in outputs.items() for x in (k, v)]
    _refused(capsys, argv, "external-data file", [model, data, buf])


# 3. -o or --report pointing at the calibration buffer overwrote the buffer (also a file of a buffer folder).
@pytest.mark.parametrize("flag", ["-o", "--report"])
def test_outputs_cannot_be_the_calibration_buffer(model, buf, tmp_path, capsys, flag):
    outputs = {"-o": tmp_path / "o.onnx", "--report": tmp_path / "r.json", flag: buf}
    argv = [model, "--calib", buf] + [x for k, v in outputs.items() for x in (k, v)]
    _refused(capsys, argv, "calibration buffer", [model, buf])
    folder = tmp_path / "calib"
    folder.mkdir()
    parts = [folder / "a.npz", folder / "b.npz"]
    for i, p in enumerate(parts):
        np.savez(p, tokens=tokens(seed=i))
    outputs[flag] = parts[1]
    argv = [model, "--calib", folder] + [x for k, v in outputs.items() for x in (k, v)]
    _refused(capsys, argv, "calibration buffer folder", [model, *parts])


# 4. --report equal to -o: exit 0, the report silently lost (same for --plot).
def test_outputs_cannot_collide(model, buf, tmp_path, capsys):
    out = tmp_path / "o.onnx"
    _refused(capsys, [model, "--calib", buf, "-o", out, "--report", out], "would both write", [model, buf])
    _refused(capsys, [model, "--calib", buf, "-o", out, "--plot", out], "would both write", [model, buf])
    _refused(capsys, [model, "--calib", buf, "-o", out, "--plot", tmp_path / "p", "--report", tmp_path / "p" / "atm_alpha.png"],
             "would both write", [model, buf])
    assert not out.exists() and not (tmp_path / "p").exists()


# 5. Unreadable models gave a traceback and exit 1.
@pytest.mark.parametrize("kind,needle", [
    ("ir_version", "IR version 99"),
    ("shapes", "ONNX checker"),
    ("nan", "NaN"),
    ("short_external", "truncated"),
])
def test_unreadable_models_are_refused(tmp_path, buf, capsys, kind, needle):
    path = tmp_path / "bad.onnx"
    if kind == "ir_version":
        mlp_model(path, ir_version=99)
    elif kind == "shapes":
        mlp_model(path, w2_shape=(20, 16))  # a 20x16 weight after a 64-wide layer
    elif kind == "nan":
        mlp_model(path, nan=True)
    else:
        mlp_model(path, external=True)
        data = tmp_path / "bad.onnx.data"
        data.write_bytes(data.read_bytes()[:-100])
    _refused(capsys, [path, "--calib", buf, "-o", tmp_path / "o.onnx"], needle, [path, buf])
    assert not (tmp_path / "o.onnx").exists()


def test_inf_outside_weights_is_allowed(tmp_path):
    """An Inf constant that is a mask or a clamp bound is legitimate; only NaN anywhere / Inf in weights is refused."""
    from qvla_compiler.core.io_contract import validate_model
    from qvla_compiler.core.model_io import load_model

    path = mlp_model(tmp_path / "m.onnx")
    proto = onnx.load(path)
    proto.graph.initializer.append(numpy_helper.from_array(np.array(-np.inf, np.float32), "lo"))
    proto.graph.node.append(helper.make_node("Max", ["y", "lo"], ["y_clamped"]))
    proto.graph.output[0].name = "y_clamped"
    onnx.save(proto, path)
    validate_model(path, load_model(path))


def _reshape_mlp(path, *, k=256, bad_width=False, constant_weight=False, ort_ops=False, unknown_op=False):
    """x (B, T, k) -> Reshape(shape initializer) -> MatMul(W (k, 128), 128 KiB) [-> ORT-optimizer ops]: external
    data with every tensor in the data file, so shape inference needs the Reshape operand from it."""
    rng = np.random.default_rng(0)
    w = rng.standard_normal((k + 8 if bad_width else k, 128)).astype(np.float32)
    inits = [numpy_helper.from_array(np.array([0, -1, k], np.int64), "shape")]
    nodes = [helper.make_node("Reshape", ["x", "shape"], ["xr"])]
    if constant_weight:
        nodes.append(helper.make_node("Constant", [], ["W"], value=numpy_helper.from_array(w, "W")))
    else:
        inits.append(numpy_helper.from_array(w, "W"))
    nodes.append(helper.make_node("MatMul", ["xr", "W"], ["y"], name="fc"))
    out = "y"
    if ort_ops:  # what onnxruntime.transformers.optimizer emits: an ORT default-domain op, com.microsoft without an import
        inits.append(numpy_helper.from_array(np.ones(128, np.float32), "gamma"))
        nodes += [helper.make_node("SimplifiedLayerNormalization", ["y", "gamma"], ["n"], epsilon=1e-6, axis=-1),
                  helper.make_node("SkipSimplifiedLayerNormalization", ["n", "y", "gamma"], ["z"], domain="com.microsoft")]
        out = "z"
    if unknown_op:
        nodes.append(helper.make_node("MatMull", [out, "W"], ["u"]))
        out = "u"
    graph = helper.make_graph(nodes, "reshape_mlp", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", "T", k])],
                              [helper.make_tensor_value_info(out, TensorProto.FLOAT, None)], inits)  # shape: inferred
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10)
    onnx.save(model, path, save_as_external_data=True, all_tensors_to_one_file=True, location="w.data", size_threshold=0)
    return path


@pytest.mark.parametrize("kwargs,needle", [
    ({}, None),
    ({"constant_weight": True}, None),
    ({"ort_ops": True}, None),
    ({"bad_width": True}, "ONNX checker"),
    ({"bad_width": True, "constant_weight": True}, "ONNX checker"),
    ({"unknown_op": True}, "MatMull"),
])
def test_model_checker_without_loading_weights(tmp_path, kwargs, needle):
    """The checker sees external shape operands and ORT's own ops, and still catches a mis-shaped large weight."""
    import onnx_ir as ir

    from qvla_compiler.core.errors import QvlaInputError
    from qvla_compiler.core.io_contract import validate_model
    from qvla_compiler.core.model_io import load_model

    path = _reshape_mlp(tmp_path / "m.onnx", **kwargs)
    model = load_model(path)
    before = ir.serde.serialize_model(model).SerializeToString()
    if needle is None:
        validate_model(path, model)
    else:
        with pytest.raises(QvlaInputError, match=needle):
            validate_model(path, model)
    assert ir.serde.serialize_model(model).SerializeToString() == before  # the model is not touched


# 6. Buffers that do not fit the model gave a traceback.
@pytest.mark.parametrize("kind,needle", [
    ("shared_dim", "dimension 'T'"),
    ("gather_range", "table of 16 rows"),
    ("zero_d", "0-d array"),
    ("folder_axes", "axis 1"),
])
def test_buffers_that_do_not_fit_are_refused(tmp_path, capsys, kind, needle):
    path = mlp_model(tmp_path / "m.onnx", positions=kind == "shared_dim")
    calib = tmp_path / "buf.npz"
    keep = [path]
    if kind == "shared_dim":  # tokens has T=5, pos has T=4
        np.savez(calib, tokens=tokens(t=5), pos=tokens(t=4, high=8))
    elif kind == "gather_range":  # token ids past the 16-row embedding table
        np.savez(calib, tokens=tokens(high=21) + 5)
    elif kind == "zero_d":
        np.savez(calib, tokens=np.array(3))
    else:  # folder files that differ on T
        calib = tmp_path / "calib"
        calib.mkdir()
        np.savez(calib / "a.npz", tokens=tokens(t=3))
        np.savez(calib / "b.npz", tokens=tokens(t=5))
        keep += [calib / "a.npz", calib / "b.npz"]
    if calib.is_file():
        keep.append(calib)
    _refused(capsys, [path, "--calib", calib, "-o", tmp_path / "o.onnx"], needle, keep)
    assert not (tmp_path / "o.onnx").exists()


def test_buffer_inside_the_gather_table_compiles(tmp_path, capsys):
    path = mlp_model(tmp_path / "m.onnx", positions=True)
    calib = tmp_path / "buf.npz"
    np.savez(calib, tokens=np.array([[0, 15, -16]] * 4, np.int64), pos=tokens(high=8))  # -16 is a valid Gather index
    assert compile_main([str(path), "--calib", str(calib), "-o", str(tmp_path / "o.onnx"), "--bits", "w8a8"]) == 0


# 7. -o / --report / --plot that is an existing directory, lies under a regular file, or under /proc.
@pytest.mark.parametrize("flag", ["-o", "--report", "--plot"])
@pytest.mark.parametrize("where", ["directory", "under_file", "proc"])
def test_unwritable_output_locations_are_refused_before_compiling(model, buf, tmp_path, capsys, flag, where):
    outputs = {"-o": tmp_path / "o.onnx", "--report": None, "--plot": None}
    if where == "directory":
        target = tmp_path / "a_dir"
        target.mkdir()
        if flag == "--plot":  # a plot folder may exist; a regular file there may not
            target = tmp_path / "a_file"
            target.write_text("x")
        needle = "directory" if flag != "--plot" else "not a directory"
    elif where == "under_file":
        target = model / "sub" / "out"  # model is a regular file
        needle = "is a file, not a directory"
    else:
        target = "/proc/qvla-out"
        needle = "/proc"
    outputs[flag] = target
    argv = [model, "--calib", buf] + [x for k, v in outputs.items() if v is not None for x in (k, v)]
    _refused(capsys, argv, needle, [model, buf])
    assert not (tmp_path / "o.onnx").exists()


# 8. argparse errors printed the 17-line usage block.
@pytest.mark.parametrize("command,argv", [
    ("compile", ["m.onnx", "--bits", "w3a3"]),
    ("compile", []),
    ("export", []),
    ("eval", ["m.onnx", "--episodes", "many"]),
    ("calib", ["m.onnx"]),
])
def test_usage_errors_are_one_line(capsys, command, argv):
    if command == "compile":
        entry = compile_main
    elif command == "export":
        from qvla_compiler.models.export import main as entry
    elif command == "eval":
        from qvla_compiler.runtime.evaluate import main as entry
    else:
        from qvla_compiler.runtime.calibrate import main as entry
    with pytest.raises(SystemExit) as exc:
        entry(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ": error: " in err, err


# 9. SIGTERM mid-compile left a qvla-weights-* copy of the weights in TMPDIR; SIGINT printed a traceback.
_SLOW_COMPILE = textwrap.dedent("""
    import sys, time
    import qvla_compiler.cli as cli
    from qvla_compiler.core.probes import make_session

    def slow_compile(model, buffer, config, overrides=(), **kwargs):
        make_session(model)  # the model's weights now sit in a qvla-weights-* folder of TMPDIR
        print("ready", flush=True)
        time.sleep(120)

    cli.compile_model = slow_compile
    sys.exit(cli.main(sys.argv[1:]))
""")


@pytest.mark.parametrize("sig,code,word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
def test_signals_clean_up_and_print_one_line(model, buf, tmp_path, sig, code, word):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out, report = tmp_path / "o.onnx", tmp_path / "r.json"
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_COMPILE, str(model), "--calib", str(buf), "-o", str(out),
                             "--report", str(report)],
                            env={**os.environ, "TMPDIR": str(tmp)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # a run started in the background (`cmd &`, nohup) inherits SIGINT ignored, and
                            # Python then never raises KeyboardInterrupt: give the child the default, as a terminal does
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        assert [p.name for p in tmp.iterdir() if p.name.startswith("qvla-weights-")]
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in stderr, stderr
    assert [p.name for p in tmp.iterdir() if "qvla" in p.name] == []  # (onnxruntime leaves a .ses file of its own)
    assert not out.exists() and not report.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_internal_errors_are_one_line_and_debug_shows_the_traceback(model, buf, tmp_path, capsys, monkeypatch):
    import qvla_compiler.cli as cli

    def broken(*args, **kwargs):
        raise ValueError("negative dimensions are not allowed")

    monkeypatch.setattr(cli, "compile_model", broken)
    argv = [str(model), "--calib", str(buf), "-o", str(tmp_path / "o.onnx")]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err == ("qvla-compile: internal error: ValueError: negative dimensions are not allowed "
                   "(run with --debug for the traceback)")
    assert cli.main(argv + ["--debug"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "in broken" in err
    assert err.strip().splitlines()[-1].startswith("qvla-compile: internal error: ValueError")


@pytest.mark.parametrize("command", ["eval", "calib", "export"])
def test_internal_errors_of_the_other_commands(tmp_path, capsys, monkeypatch, command):
    if command == "eval":
        from qvla_compiler.runtime import evaluate as module
        argv, prog = ["m.onnx"], "qvla-eval"
    elif command == "calib":
        from qvla_compiler.runtime import calibrate as module
        argv, prog = ["m.onnx", "-o", str(tmp_path / "b.npz")], "qvla-calib"
    else:
        from qvla_compiler.models import export as module
        argv, prog = ["-o", str(tmp_path / "m.onnx")], "qvla-export"

    def broken(*args, **kwargs):
        raise KeyError("boom")

    monkeypatch.setattr(module, "run", broken)
    assert module.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"{prog}: internal error: KeyError: 'boom'"), err
    assert module.main(argv + ["--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_output_checks_of_the_other_commands(tmp_path, capsys):
    from qvla_compiler.models import export
    from qvla_compiler.runtime import calibrate, evaluate

    policy = tmp_path / "p.onnx"
    policy.write_bytes(b"not read: the output check comes first")
    assert evaluate.main([str(policy), "--out", str(policy)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert evaluate.main([str(policy), "--out", "/proc/r.json"]) == 2
    assert "/proc" in capsys.readouterr().err
    assert calibrate.main([str(policy), "-o", str(tmp_path)]) == 2
    assert "existing directory" in capsys.readouterr().err
    ckpt = tmp_path / "c.pt"
    ckpt.write_bytes(b"x")
    assert export.main(["--checkpoint", str(ckpt), "-o", str(ckpt)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refusing to overwrite" in err
    assert policy.read_bytes().startswith(b"not read") and ckpt.read_bytes() == b"x"


# 10. qvla-eval checked input names but not dtypes/shapes: an ORT traceback at the first step.
def _policy(path, tokens_type=TensorProto.INT64, state_dim=None, noise_last=4):
    from qvla_compiler.runtime.envs import STATE_DIM

    state_dim = STATE_DIM if state_dim is None else state_dim
    h = 8
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["B", 3, 64, 64]),
              helper.make_tensor_value_info("tokens", tokens_type, ["B", 20]),
              helper.make_tensor_value_info("state", TensorProto.FLOAT, [1, state_dim]),
              helper.make_tensor_value_info("noise", TensorProto.FLOAT, ["B", h, noise_last])]
    inits = [numpy_helper.from_array(np.zeros((state_dim, h * 4), np.float32), "W"),
             numpy_helper.from_array(np.array([-1, h, 4], np.int64), "shape")]
    nodes = [helper.make_node("MatMul", ["state", "W"], ["sw"]), helper.make_node("Reshape", ["sw", "shape"], ["s3"]),
             helper.make_node("ReduceSum", ["image"], ["im"], keepdims=0),
             helper.make_node("Cast", ["tokens"], ["tf"], to=TensorProto.FLOAT),
             helper.make_node("ReduceSum", ["tf"], ["tk"], keepdims=0),
             helper.make_node("ReduceSum", ["noise"], ["nz"], keepdims=0),
             helper.make_node("Add", ["im", "tk"], ["c1"]), helper.make_node("Add", ["c1", "nz"], ["c2"]),
             helper.make_node("Add", ["s3", "c2"], ["a"]), helper.make_node("Tanh", ["a"], ["actions"])]
    graph = helper.make_graph(nodes, "policy", inputs, [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["B", h, 4])],
                              inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, path)
    return path


@pytest.mark.parametrize("kwargs,needle", [
    ({"tokens_type": TensorProto.FLOAT}, "'tokens'"),
    ({"state_dim": 99}, "'state'"),
    ({"noise_last": 7}, "'noise'"),
])
def test_eval_checks_policy_input_dtypes_and_shapes(tmp_path, capsys, kwargs, needle):
    from qvla_compiler.runtime import evaluate

    path = _policy(tmp_path / "p.onnx", **kwargs)
    rc = evaluate.main([str(path), "--suite", "goal", "--episodes", "1", "--max-steps", "4", "--threads", "1",
                        "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and needle in err and err.startswith("qvla-eval: error: "), err


def test_eval_accepts_a_policy_that_fits(tmp_path, capsys):
    from qvla_compiler.runtime.policy import OnnxPolicy

    policy = OnnxPolicy(_policy(tmp_path / "p.onnx"), threads=1)
    assert policy.horizon == 8


# ---------------------------------------------------------------------------------------------
# Issue 34: bounded reading of buffers (item 1), a model and its data replaced as a pair (item 3),
# leftovers of killed runs removed by the next run (item 4).

@contextlib.contextmanager
def _deadline(seconds=60):
    """A hang (a FIFO opened for reading) fails the test instead of blocking the suite."""
    def expire(signum, frame):
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _entries(*folders):
    return {p for f in folders for p in f.iterdir()}


def _npy_bytes(array, version=None):
    out = io.BytesIO()
    np.lib.format.write_array(out, array, version=version, allow_pickle=True)
    return out.getvalue()


def _npz(path, members):
    """An .npz of raw members (name -> bytes), written as np.savez_compressed would."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def _zip_bomb(path, shape=(2**21, 8)):
    """A valid .npz whose int64 `tokens` of zeros (128 MiB) deflates to ~130 KB, written in 1 MiB blocks."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<i8", "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z, z.open("tokens.npy", "w", force_zip64=True) as f:
        f.write(header.getvalue())
        for _ in range(int(np.prod(shape)) * 8 // 2**20):
            f.write(bytes(2**20))
    return path


@pytest.mark.parametrize("kind,needle", [
    ("not_npy", "member 'tokens' is not a .npy array"),
    ("no_npy_header", "is not a readable .npy array"),
    ("object_dtype", "holds Python objects"),
    ("truncated", "but the member holds only"),
    ("zip_bomb", "a zip bomb?"),
    ("past_limit", "the default limit for this model"),
])
def test_buffer_members_are_checked_before_they_are_read(model, tmp_path, capsys, monkeypatch, kind, needle):
    """Every member's header and sizes are read first: what is not a .npy array, a pickle, a header the
    member cannot hold, a zip bomb or more than the model's limit is exit 2 with one line, not a load."""
    from qvla_compiler.core import calib_buffer

    buf = tmp_path / "bad.npz"
    if kind == "not_npy":  # was exit 1: AttributeError 'bytes' object has no attribute 'ndim'
        _npz(buf, {"tokens": b"hello"})
    elif kind == "no_npy_header":
        _npz(buf, {"tokens.npy": b"hello"})
    elif kind == "object_dtype":
        _npz(buf, {"tokens.npy": _npy_bytes(np.array([[1, 2]], dtype=object))})
    elif kind == "truncated":
        _npz(buf, {"tokens.npy": _npy_bytes(tokens())[:-8]})
    elif kind == "zip_bomb":
        _zip_bomb(buf)
    else:  # the default limit, shrunk to 4 samples of this model's input
        monkeypatch.setattr(calib_buffer, "SAMPLE_CAP", 1)
        monkeypatch.setattr(calib_buffer, "MIN_MAX_BYTES", 0)
        np.savez(buf, tokens=tokens(n=5, t=1024))
    before = _entries(tmp_path)
    with _deadline():
        _refused(capsys, [model, "--calib", buf, "-o", tmp_path / "o.onnx"], needle, [model, buf])
    assert _entries(tmp_path) == before


def test_a_zip_bomb_is_refused_from_its_header_in_bounded_memory(tmp_path):
    """The member's sizes are read, not its data: a bomb costs neither its size nor time; an explicit
    limit trusts the ratio but still bounds the bytes."""
    from qvla_compiler.core.calib_buffer import load_calibration_buffer
    from qvla_compiler.core.errors import QvlaInputError
    from qvla_compiler.core.model_io import load_model

    model = load_model(mlp_model(tmp_path / "m.onnx"))
    bomb = _zip_bomb(tmp_path / "bomb.npz")
    for max_bytes, needle in [(None, "ratio"), (64 * 2**20, "more than 64.0 MiB, the limit given")]:
        tracemalloc.start()
        start = time.perf_counter()
        with pytest.raises(QvlaInputError, match=needle):
            load_calibration_buffer(bomb, model, max_bytes=max_bytes)
        seconds, peak = time.perf_counter() - start, tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert seconds < 1.0 and peak < 4 * 2**20, (seconds, peak)  # 128 MiB declared


def test_buffer_reading_costs_the_arrays_once(tmp_path):
    """A folder of files (C and Fortran order, .npy format 1.0 and 2.0, deflated or stored, one through a
    symlink inside the folder, a hidden write in progress skipped) reads back exactly as np.load gives
    it, allocating the concatenated arrays once: no second copy (a Fortran-order file is read whole
    first, then transposed into place)."""
    from qvla_compiler.core.calib_buffer import load_calibration_buffer
    from qvla_compiler.core.model_io import load_model

    model = load_model(_reshape_mlp(tmp_path / "m.onnx"))
    folder = tmp_path / "calib"
    (folder / "real").mkdir(parents=True)
    rng = np.random.default_rng(0)
    parts = [rng.standard_normal((n, 16, 256)).astype(np.float32) for n in (400, 300, 100, 200)]
    np.savez(folder / "a.npz", x=parts[0])
    np.savez_compressed(folder / "b.npz", x=np.asfortranarray(parts[1]))
    _npz(folder / "c.npz", {"x.npy": _npy_bytes(parts[2], version=(2, 0))})
    np.savez(folder / "real" / "d.npz", x=parts[3])
    (folder / "d.npz").symlink_to(Path("real") / "d.npz")
    (folder / ".e.npz.qvla-1-abcdef-x1.npz").write_bytes(b"a write in progress")
    held = sum(p.nbytes for p in parts)
    tracemalloc.start()
    buffer = load_calibration_buffer(folder, model)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert np.array_equal(buffer.arrays["x"], np.concatenate(parts))
    # the previous reader held 2x: the parts, then their concatenation
    assert peak < held + parts[1].nbytes + 4 * 2**20, (peak, held)


@pytest.mark.parametrize("kind,needle", [
    ("fifo_in_folder", "b.npz is a FIFO"),
    ("socket_in_folder", "b.npz is a socket"),
    ("fifo_given", "fifo.npz is a FIFO"),
    ("device_given", "/dev/null is a character device"),
    ("symlink_outside", "outside the calibration folder"),
    ("symlink_loop", "cannot be read"),
])
def test_only_regular_files_are_read_from_a_buffer(model, buf, tmp_path, capsys, monkeypatch, kind, needle):
    """A FIFO named b.npz in a calibration folder hung the compile forever; FIFOs, sockets and devices
    are named and refused, and a folder's symlinks stay inside the folder (as external data does)."""
    folder = tmp_path / "calib"
    folder.mkdir()
    np.savez(folder / "a.npz", tokens=tokens())
    calib, keep = folder, [model, buf, folder / "a.npz"]
    if kind == "fifo_in_folder":
        os.mkfifo(folder / "b.npz")
    elif kind == "socket_in_folder":
        monkeypatch.chdir(folder)  # a socket's path must be short
        server = socket.socket(socket.AF_UNIX)
        server.bind("b.npz")
        monkeypatch.chdir(tmp_path)
    elif kind == "fifo_given":
        os.mkfifo(tmp_path / "fifo.npz")
        calib = tmp_path / "fifo.npz"
    elif kind == "device_given":
        calib, keep = Path("/dev/null"), [model, buf]
    elif kind == "symlink_outside":
        (folder / "b.npz").symlink_to(buf)
    else:
        (folder / "b.npz").symlink_to(folder / "c.npz")
        (folder / "c.npz").symlink_to(folder / "b.npz")
    before = _entries(tmp_path, folder)
    with _deadline():
        _refused(capsys, [model, "--calib", calib, "-o", tmp_path / "o.onnx"], needle, keep)
    assert _entries(tmp_path, folder) == before


def _linear_ir(seed):
    """x (B, 32) -> MatMul W (32, 16 + 8 seed): a model whose weight goes to external data; models of
    different seeds lay their data out differently, so a model reading another's data is seen."""
    import onnx_ir as ir

    n = 16 + 8 * seed
    w = np.random.default_rng(seed).standard_normal((32, n)).astype(np.float32)
    x = ir.Value(name="x", shape=ir.Shape(["B", 32]), type=ir.TensorType(ir.DataType.FLOAT))
    weight = ir.Value(name="W", shape=ir.Shape([32, n]), type=ir.TensorType(ir.DataType.FLOAT),
                      const_value=ir.tensor(w, name="W"))
    node = ir.node("MatMul", [x, weight], name="mm")
    node.outputs[0].name, node.outputs[0].dtype, node.outputs[0].shape = "y", ir.DataType.FLOAT, ir.Shape(["B", n])
    graph = ir.Graph([x], [node.outputs[0]], nodes=[node], initializers=[weight], opset_imports={"": 21})
    return ir.Model(graph, ir_version=10)


def _pair_output(path):
    """What the model at `path` computes with its data (None: it does not load or run)."""
    import onnxruntime as ort

    try:
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return session.run(None, {"x": np.ones((1, 32), np.float32)})[0].tobytes()
    except Exception:
        return None


def _old_pair(folder):
    from qvla_compiler.core.model_io import save_model

    folder.mkdir()
    save_model(_linear_ir(0), folder / "o.onnx", external_data=True)
    return folder / "o.onnx"


class _FailAt:
    """os.replace / os.link raising OSError at call `k` (and every later one if `after`)."""

    def __init__(self, monkeypatch, k, after=False):
        self.calls, self.k, self.after = 0, k, after
        for name in ("replace", "link"):
            real = getattr(os, name)
            monkeypatch.setattr(os, name, self._wrap(real))

    def _wrap(self, real):
        def step(*args, **kwargs):
            self.calls += 1
            if self.calls - 1 == self.k or self.after and self.calls - 1 > self.k:
                raise OSError(5, "injected failure")
            return real(*args, **kwargs)
        return step


@pytest.mark.parametrize("after", [False, True], ids=["one_failure", "failures_from_then_on"])
def test_a_failure_at_any_step_leaves_a_whole_pair(tmp_path, monkeypatch, after):
    """Saving onto an existing OUT.onnx + OUT.onnx.data pair: a failure at any rename or link (and, with
    `after`, at every one after it, so the restore fails too) leaves a pair that runs as the old model or
    as the new one; once a restore completes, the old pair is byte-identical and nothing else is left
    (a failed hard link falls back to a copy, and the save goes on)."""
    from qvla_compiler.core.model_io import save_model

    reference = _old_pair(tmp_path / "ref")
    old = _pair_output(reference)
    save_model(_linear_ir(1), tmp_path / "ref" / "new.onnx", external_data=True)
    new = _pair_output(tmp_path / "ref" / "new.onnx")
    path = _old_pair(tmp_path / "count")
    with monkeypatch.context() as m:
        counter = _FailAt(m, k=10**6)
        save_model(_linear_ir(1), path, external_data=True)
    assert counter.calls >= 5  # ir.save's own data rename, two links, three renames
    for k in range(counter.calls):
        path = _old_pair(tmp_path / f"k{k}")
        digests = {p: _digest(p) for p in (path, path.with_name("o.onnx.data"))}
        with monkeypatch.context() as m:
            _FailAt(m, k, after)
            try:
                save_model(_linear_ir(1), path, external_data=True)
                failed = False
            except OSError as exc:
                assert "injected" in str(exc)
                failed = True
        got = _pair_output(path)
        assert got in (old, new) and got is not None, k
        left = {p.name for p in path.parent.iterdir()} - {"o.onnx", "o.onnx.data"}
        if not failed:  # a failed hard link is replaced by a copy
            assert got == new and not left, (k, left)
        elif not after:
            assert got == old and {p: _digest(p) for p in digests} == digests, k
            assert not left, (k, left)
        else:  # what is left is what the model reads
            assert all(n.startswith(".o.onnx.data.qvla-old-") for n in left), (k, left)
            assert got == old or not left, k


def _killed_save(path, k):
    """Save the new model onto `path` in a forked child that SIGKILLs itself at its k-th rename, link or
    removal; returns the child's wait status (0: it finished with fewer steps)."""
    from qvla_compiler.core.model_io import save_model

    pid = os.fork()
    if pid == 0:  # the child never returns into pytest
        try:
            calls = [0]

            def step(real):
                def run(*args, **kwargs):
                    calls[0] += 1
                    if calls[0] - 1 == k:
                        os.kill(os.getpid(), signal.SIGKILL)
                    return real(*args, **kwargs)
                return run

            for name in ("replace", "link", "unlink", "rmdir"):
                setattr(os, name, step(getattr(os, name)))
            save_model(_linear_ir(1), path, external_data=True)
        finally:
            os._exit(0)
    return os.waitpid(pid, 0)[1]


def test_a_kill_at_any_step_leaves_a_whole_pair_that_the_next_save_cleans(tmp_path):
    """SIGKILL (nothing runs after it) at each rename, link and removal of a save onto an existing
    pair: the pair on disk runs as the old model or the new one, and the next save there leaves only
    its own pair (the killed run's staging folder and second name removed)."""
    from qvla_compiler.core.model_io import save_model

    reference = _old_pair(tmp_path / "ref")
    old = _pair_output(reference)
    save_model(_linear_ir(1), tmp_path / "ref" / "new.onnx", external_data=True)
    new = _pair_output(tmp_path / "ref" / "new.onnx")
    save_model(_linear_ir(2), tmp_path / "ref" / "next.onnx", external_data=True)
    after_next = _pair_output(tmp_path / "ref" / "next.onnx")
    seen, k = [], 0
    while True:
        path = _old_pair(tmp_path / f"k{k}")
        status = _killed_save(path, k)
        got = _pair_output(path)
        assert got in (old, new) and got is not None, k
        if status == 0:  # k past the last step: the save completed
            assert got == new
            break
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status
        seen.append("old" if got == old else "new")
        save_model(_linear_ir(2), path, external_data=True)
        assert _pair_output(path) == after_next
        assert sorted(p.name for p in path.parent.iterdir()) == ["o.onnx", "o.onnx.data"], k
        k += 1
    assert k >= 8 and "old" in seen and "new" in seen, seen


def test_compiling_onto_a_pair_whose_model_cannot_be_replaced_keeps_the_old_pair(model, buf, tmp_path, capsys,
                                                                                  monkeypatch):
    """Was: exit 1 after OUT.onnx.data had been replaced, so the previous good model no longer loaded."""
    out = tmp_path / "out" / "o.onnx"
    assert compile_main([str(model), "--calib", str(buf), "-o", str(out), "--external-data", "--bits", "w8a8"]) == 0
    capsys.readouterr()
    pair = [out, out.with_name("o.onnx.data")]
    digests = {p: _digest(p) for p in [model, buf, *pair]}
    real = os.replace

    def replace(src, dst, **kwargs):
        if Path(dst) == out and Path(src).name == out.name and Path(src).parent != out.parent:  # the new model
            raise PermissionError(13, "Permission denied", str(dst))
        return real(src, dst, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    rc = compile_main([str(model), "--calib", str(buf), "-o", str(out), "--external-data", "--bits", "w4a8"])
    err = capsys.readouterr().err.strip()
    # exit 1 (docs/io-contract.md: an I/O error is reported as an internal error), 2 once issue 34 item 5 makes it bad input
    assert rc in (1, 2) and len(err.splitlines()) == 1 and "Permission denied" in err, (rc, err)
    assert {p: _digest(p) for p in digests} == digests
    assert sorted(p.name for p in out.parent.iterdir()) == ["o.onnx", "o.onnx.data"]


def _finished_pid():
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_leftovers_of_dead_runs_are_removed_and_live_ones_kept(model, buf, tmp_path, monkeypatch):
    """Temporary folders and files carry the owning process id: a run removes those whose process is
    gone (TMPDIR's weight folders, the output folder's staging folders, temporary reports, second names
    of an old model's data), and keeps a live process's, another host's and names it does not own."""
    from qvla_compiler.core import leftovers, probes

    probes._weights.path()  # this process's weight folder stays where it is
    tmp, out = tmp_path / "tmp", tmp_path / "out"
    tmp.mkdir(), out.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    live = subprocess.Popen(["sleep", "60"])
    dead = _finished_pid()
    names = {(tmp, "qvla-weights-"): "", (out, ".qvla-"): "", (out, ".r.json.qvla-"): ".json",
             (out, ".o.onnx.data.qvla-old-"): ""}
    try:
        made = {}
        for (folder, prefix), suffix in names.items():
            for owner, pid in (("dead", dead), ("live", live.pid)):
                path = folder / (leftovers.owner_prefix(prefix, pid) + "abc123" + suffix)
                if suffix or "old" in prefix:
                    path.write_bytes(b"x")
                else:
                    path.mkdir()
                    (path / "weights.bin").write_bytes(b"x" * 1000)
                made[path] = owner
        foreign = [tmp / f"qvla-weights-{dead}-000000-abc123", tmp / "qvla-weights-abc123", out / ".qvla-abc123"]
        for path in foreign:
            path.mkdir()
        rc = compile_main([str(model), "--calib", str(buf), "-o", str(out / "o.onnx"), "--report", str(out / "r.json"),
                           "--external-data", "--bits", "w8a8"])
        assert rc == 0
        assert {p for p, owner in made.items() if p.exists()} == {p for p, owner in made.items() if owner == "live"}
        assert all(p.exists() for p in foreign)
    finally:
        live.kill()
        live.wait()


def test_a_killed_compile_is_cleaned_by_the_next_run(model, buf, tmp_path, monkeypatch):
    """SIGKILL mid-compile (nothing can catch it) left its weights copy in TMPDIR for good."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_COMPILE, str(model), "--calib", str(buf), "-o",
                             str(tmp_path / "o.onnx")], env={**os.environ, "TMPDIR": str(tmp)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
    finally:
        proc.kill()
        proc.communicate(timeout=60)
    assert [p.name for p in tmp.iterdir() if p.name.startswith(f"qvla-weights-{proc.pid}-")]
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    assert compile_main([str(model), "--calib", str(buf), "--explain"]) == 0
    assert [p.name for p in tmp.iterdir() if "qvla" in p.name] == []  # (onnxruntime leaves a .ses file of its own)
    assert not (tmp_path / "o.onnx").exists()
