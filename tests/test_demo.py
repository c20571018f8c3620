"""qvla-demo's build folder is a cache keyed by the checkpoint's digest (models/demo.py), and what it
prints: the success table (Wilson intervals, the paired test against float, no nan), the in-loop time
said for what it is, the latency block's warning on a busy machine, no third-party lines from export.

The export, calibration, compile and evaluation steps are replaced by recorders: this is about
which steps run when, not about their results (tests/test_model.py, tests/test_runtime.py and
tests/test_cli.py cover those)."""

import io
import json
import logging

import numpy as np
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


def test_the_table_pairs_compiled_with_float_and_says_what_in_loop_time_is(steps, tmp_path, monkeypatch, capsys):
    """The compiled model is evaluated with --paired against float's result of the same run; its row
    shows b / c and the exact McNemar p, float's row a dash (never nan); the in-loop chunk times move
    under the table with a line saying they are not the latency; the latency block runs apart."""
    _, ran = steps
    build = tmp_path / "build"
    evals = []

    def fake_evaluate(argv):
        evals.append(argv)
        out = argv[argv.index("--out") + 1]
        compiled = "--paired" in argv
        if compiled:  # float's result is there already: the same run's, on the same seeds
            assert argv[argv.index("--paired") + 1] == str(build / "eval.float.json")
            assert json.loads((build / "eval.float.json").read_text())["suites"]["spatial"]["successes"] == 18
        suite = {"successes": 17 if compiled else 18, "episodes": 20, "ci95": [0.64, 0.95] if compiled else [0.70, 0.97]}
        result = {"suites": {"spatial": suite}, "average_success_rate": suite["successes"] / 20,
                  "action_error": {"mean_abs": 0.0111} if compiled else None,
                  "latency_ms": {"mean_chunk": 9.5 if compiled else 19.0}}
        if compiled:
            result["paired"] = {"against": argv[argv.index("--paired") + 1], "pairs": 20, "reference_only": 2,
                                "model_only": 1, "mcnemar_p": 1.0}
        open(out, "w").write(json.dumps(result))
        return 0

    def fake_compile(argv):
        open(argv[argv.index("--report") + 1], "w").write(json.dumps({"census": {"on_integer_kernel": 60, "selected": 60}}))
        open(argv[argv.index("-o") + 1], "w").write("compiled")
        return 0

    latency = []
    monkeypatch.setattr(evaluate, "main", fake_evaluate)
    monkeypatch.setattr(cli, "main", fake_compile)
    monkeypatch.setattr(demo, "print_latency", lambda models, buffer: latency.append(list(models)))
    assert demo.main(["--build", str(build), "--episodes", "20"]) == 0
    assert "--paired" not in evals[0] and "--reference" in evals[1] and latency == [["float", "w4a8"]]
    out = capsys.readouterr().out
    table = out[out.index("== success per suite"):].splitlines()
    assert "95% Wilson interval" in table[0]
    assert table[1].split() == ["model", "spatial", "average", "|a", "-", "a_float|", "paired", "vs", "float"]
    assert table[2].split() == ["float", "18/20", "[0.70,0.97]", "0.900", "-", "-"]
    assert table[3].split() == ["w4a8", "17/20", "[0.64,0.95]", "0.850", "0.0111", "2", "/", "1,", "p", "=", "1"]
    assert table[4].startswith("paired vs float: b / c = episodes only float / only w4a8 solved, of 20")
    assert table[5].startswith("in-loop time per chunk call (ms): float 19.00, w4a8 9.50: wall time in the simulator")
    assert "not the latency" in table[5] and "in-loop" not in table[1] and "nan" not in out


def test_a_failed_compile_leaves_a_row_of_dashes(steps, tmp_path, capsys):
    demo.main(["--build", str(tmp_path / "build"), "--episodes", "2"])  # the fixture's compile exits 3
    out = capsys.readouterr().out
    assert "(compile failed: no w4a8 row)" in out
    row = next(line for line in out.splitlines() if line.startswith("w4a8 "))
    assert set(row.split()) == {"w4a8", "-"} and "nan" not in out


@pytest.mark.parametrize("others, warned", [(0.1, False), (1.5, True)])
def test_the_latency_block_warns_in_one_line_when_the_machine_was_busy(tmp_path, monkeypatch, capsys, others, warned):
    buffer = tmp_path / "calib.npz"
    np.savez(buffer, x=np.ones((3, 8), np.float32))
    rows = {"float": {"median_ms": 20.0, "ratio": 1.0}, "w4a8": {"median_ms": 14.0, "ratio": 0.7}}
    monkeypatch.setattr(demo, "interleaved_latency", lambda models, feed, threads, rounds: rows)
    monkeypatch.setattr(demo, "other_load", lambda before, after, threads: {"others": others, "load1": 3.0, "cpus": 2})
    assert demo.print_latency({"float": "f.onnx", "w4a8": "q.onnx"}, buffer) == {1: rows, 2: rows}
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[1] == "1 thread(s): float 20.00 ms (x1.00), w4a8 14.00 ms (x0.70)"
    assert (len(lines) == 4) is warned and lines[-1].startswith("warning: the machine was busy") is warned
    if warned:
        assert "1.5 of its 2 cores beside the 2 measuring thread(s), load average 3.00" in lines[-1]


def test_export_drops_torch_onnx_torchvision_lines_and_only_those_only_inside_the_block():
    from qvla_compiler.models.dynamo_export import _REGISTRY_LOGGER, quiet_registry

    logger, stream = logging.getLogger(_REGISTRY_LOGGER), io.StringIO()
    handler = logging.StreamHandler(stream)
    logger.addHandler(handler)
    try:
        with quiet_registry():
            logger.warning("torchvision is not installed. Skipping %s", "torchvision::nms")
            logger.warning("another registration warning")
        logger.warning("torchvision is not installed. Skipping %s", "torchvision::roi_align")
    finally:
        logger.removeHandler(handler)
    assert stream.getvalue().splitlines() == ["another registration warning",
                                              "torchvision is not installed. Skipping torchvision::roi_align"]
