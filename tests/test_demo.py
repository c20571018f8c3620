"""qvla-demo's build folder is a cache keyed by the checkpoint's digest (models/demo.py).

The export, calibration, compile and evaluation steps are replaced by recorders: this is about
which steps run when, not about their results (tests/test_model.py, tests/test_runtime.py and
tests/test_cli.py cover those)."""

import json

import pytest

from qvla_compiler import cli
from qvla_compiler.core.hashing import file_sha256
from qvla_compiler.models import bundle_calib, demo, export
from qvla_compiler.runtime import calibrate, evaluate


@pytest.fixture
def steps(tmp_path, monkeypatch):
    checkpoint = tmp_path / "vla.pt"
    checkpoint.write_bytes(b"policy one")
    monkeypatch.setattr(export, "DEFAULT_CHECKPOINT", checkpoint)
    monkeypatch.setattr(bundle_calib, "DEFAULT_CALIBRATION", tmp_path / "calib.npz")  # none bundled
    ran = []

    def fake_export(argv):
        ran.append("export")
        open(argv[argv.index("-o") + 1], "w").write(checkpoint.read_text())
        return 0

    def fake_calibrate(argv):
        ran.append("calib")
        open(argv[argv.index("-o") + 1], "w").write("buffer")
        return 0

    def fake_evaluate(argv):
        ran.append("eval")
        suite = {"successes": 1, "episodes": 2, "ci95": [0.1, 0.9]}
        result = {"suites": {"spatial": suite}, "average_success_rate": 0.5, "latency_ms": {"mean_chunk": 1.0}}
        open(argv[argv.index("--out") + 1], "w").write(json.dumps(result))
        return 0

    monkeypatch.setattr(export, "main", fake_export)
    monkeypatch.setattr(calibrate, "main", fake_calibrate)
    monkeypatch.setattr(evaluate, "main", fake_evaluate)
    monkeypatch.setattr(cli, "main", lambda argv: ran.append(("compile", argv[argv.index("--calib") + 1])) or 3)
    return checkpoint, ran


def _names(ran):
    return [r if isinstance(r, str) else r[0] for r in ran]  # compile is logged with its --calib


def test_export_and_buffer_are_reused_for_the_same_checkpoint(steps, tmp_path):
    _, ran = steps
    build = tmp_path / "build"
    assert demo.main(["--build", str(build), "--episodes", "2"]) == 3
    assert _names(ran) == ["export", "calib", "compile", "eval"]
    ran.clear()
    assert demo.main(["--build", str(build), "--episodes", "2"]) == 3
    assert _names(ran) == ["compile", "eval"]


def test_a_new_checkpoint_is_exported_and_recalibrated(steps, tmp_path):
    checkpoint, ran = steps
    build = tmp_path / "build"
    demo.main(["--build", str(build), "--episodes", "2"])
    checkpoint.write_bytes(b"policy two")
    ran.clear()
    demo.main(["--build", str(build), "--episodes", "2"])
    assert _names(ran) == ["export", "calib", "compile", "eval"]
    assert (build / "vla.onnx").read_text() == "policy two"


def test_a_build_folder_without_its_digest_is_rebuilt(steps, tmp_path):
    _, ran = steps
    build = tmp_path / "build"
    demo.main(["--build", str(build), "--episodes", "2"])
    (build / "vla.onnx.source").unlink()
    ran.clear()
    demo.main(["--build", str(build), "--episodes", "2"])
    assert _names(ran)[:2] == ["export", "calib"]


def _bundle_buffer(tmp_path, digest: str):
    (tmp_path / "calib.npz").write_text("bundled buffer")
    (tmp_path / "calib.json").write_text(json.dumps({"checkpoint_sha256": digest}))


def test_the_bundled_buffer_of_this_checkpoint_is_used_without_recording(steps, tmp_path):
    checkpoint, ran = steps
    _bundle_buffer(tmp_path, file_sha256(checkpoint))
    demo.main(["--build", str(tmp_path / "build"), "--episodes", "2"])
    assert ran == ["export", ("compile", str(tmp_path / "calib.npz")), "eval"]


def test_a_bundled_buffer_of_another_checkpoint_is_not_used(steps, tmp_path):
    _, ran = steps
    _bundle_buffer(tmp_path, "0" * 64)
    build = tmp_path / "build"
    demo.main(["--build", str(build), "--episodes", "2"])
    assert ran == ["export", "calib", ("compile", str(build / "calib.npz")), "eval"]


def test_mt10_runs_the_same_job_on_its_checkpoint_and_suite(steps, tmp_path, monkeypatch, capsys):
    _, ran = steps
    monkeypatch.setattr(demo, "MT10_CHECKPOINT", tmp_path / "vla-mt10.pt")
    assert demo.main(["--suite", "mt10", "--build", str(tmp_path / "b")]) == 2  # none bundled: one line
    err = capsys.readouterr().err.strip()
    assert err.startswith("qvla-demo: no checkpoint at") and "qvla-reproduce --suite mt10" in err and "\n" not in err
    assert ran == []
    policy = tmp_path / "run" / "vla.pt"
    policy.parent.mkdir()
    policy.write_bytes(b"an MT10 policy")
    argvs = {}
    for module, name in ((export, "export"), (calibrate, "calib"), (evaluate, "eval")):
        monkeypatch.setattr(module, "main", lambda argv, f=module.main, n=name: argvs.setdefault(n, argv) and f(argv))
    demo.main(["--suite", "mt10", "--checkpoint", str(policy), "--build", str(tmp_path / "b"), "--episodes", "2"])
    assert _names(ran) == ["export", "calib", "compile", "eval"]
    assert argvs["export"][argvs["export"].index("--checkpoint") + 1] == str(policy)
    assert argvs["calib"][-2:] == argvs["eval"][-2:] == ["--suite", "mt10"]
