"""bench.run (its stage_*.py, resume.py, summary.py, targets.py, report.py) end to end on a freshly initialised tiny VLA
(models/vla.py), plus its accounting.

The end-to-end run is the real pipeline at toy size: qvla-export -> qvla-calib -> qvla-compile
(W4A8) and ORT's int4 quantizer -> interleaved latency -> qvla-eval (2 short episodes of one
suite) -> summary, RESULTS.md and PNGs; then --resume must skip what is still valid and redo what
changed.
"""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto as T
from onnx import helper as h
from onnx import numpy_helper as nh

REPO = Path(__file__).resolve().parent.parent
CONFIGS = "fp32,qv-w4a8,ort-int4"


def _bench(name: str):
    """The module bench.<name> (the repository root is on pytest's pythonpath)."""
    return importlib.import_module(f"bench.{name}")


@pytest.fixture(scope="module")
def run_module():
    return _bench("run")


@pytest.fixture(scope="module")
def eval_stage():
    return _bench("stage_eval")


@pytest.fixture(scope="module")
def report_module():
    return _bench("report")


@pytest.fixture(scope="module")
def targets_module():
    return _bench("targets")


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    import torch

    from qvla_compiler.models.vla import VLA, VLAConfig, save_checkpoint

    cfg = VLAConfig(vision_dim=32, vision_layers=1, vision_heads=2, vision_mlp=64, llm_dim=32, llm_layers=1,
                    llm_heads=2, llm_mlp=64, dit_dim=32, dit_blocks=2, dit_heads=2, dit_mlp=64, num_steps=2)
    torch.manual_seed(0)
    model = VLA(cfg)
    torch.nn.init.normal_(model.dit.action_out.weight, std=0.1)  # else the actions ignore the input
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, model)
    return path


def _argv(ckpt, out, build, episodes=2):
    return ["--checkpoint", str(ckpt), "--configs", CONFIGS, "--episodes", str(episodes), "--suites", "spatial",
            "--max-steps", "12", "--calib-samples", "8", "--calib-per-task", "1", "--latency-reps", "3",
            "--out", str(out), "--build", str(build), "--stages", "export,calib,compile,latency,eval,report"]


@pytest.fixture(scope="module")
def bench_run(run_module, tiny_checkpoint, tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    out, build = root / "results", root / "build"
    assert run_module.main(_argv(tiny_checkpoint, out, build)) == 0
    return out, build


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def test_every_stage_writes_its_json(bench_run):
    out, build = bench_run
    export = _json(out / "export.sdefault.json")
    assert export["command"][0] == "qvla-export" and len(export["model_sha256"]) == 64
    assert _json(out / "calib.json")["command"][0] == "qvla-calib"
    comp = _json(out / "compile" / "qv-w4a8.json")
    assert comp["ok"] and comp["command"][0] == "qvla-compile"
    assert comp["census"]["selected"] == comp["census"]["on_integer_kernel"] > 0
    assert comp["bytes"]["matches_report"], comp["bytes"]
    assert 0.125 < comp["bytes"]["quantized_parts_vs_fp32"] < 0.25  # int4 + per-channel scales + bias
    assert comp["bytes"]["model_bytes"] < comp["bytes"]["fp32_model_bytes"]
    base = _json(out / "compile" / "ort-int4.json")
    assert base["ok"] and base["bytes"]["quantized_kernels"] == {"MatMulNBits": base["bytes"]["quantized_weights"]}
    lat = _json(out / "latency.json")
    rows = {(r["config"], r["threads"]): r for r in lat["rows"]}
    assert set(rows) == {(c, t) for c in CONFIGS.split(",") for t in (1, 2)}
    assert all(r["median_ms"] > 0 and r["calls"] == 3 and r["runs"] == 3 for r in rows.values())
    assert rows[("fp32", 1)]["ratio_to_fp32"] == 1.0 and rows[("fp32", 1)]["interval"] == [1.0, 1.0]
    q = rows[("qv-w4a8", 2)]  # bench/timing.py's row: the median of the run medians inside range and interval
    assert q["vs"] == "fp32" and q["ratio_range"][0] <= q["ratio_to_fp32"] <= q["ratio_range"][1]
    assert q["interval"][0] <= min(q["ratio_range"][0], q["ratio_ci95"][0]) and len(q["run_ratios"]) == 3
    assert lat["command"][:3] == ["python", "-m", "bench.run"] and lat["cpu"]["class"] and "flags" in lat["cpu"]
    assert len(lat["rounds_ms"]["1"]) == 3 and set(lat["rounds_ms"]["1"][0]["rounds_ms"]) == set(CONFIGS.split(","))


def test_eval_json_has_success_interval_and_per_step_error(bench_run):
    from qvla_compiler.runtime.stats import wilson_interval

    out, _ = bench_run
    fp32 = _json(out / "eval" / "fp32" / "spatial.json")
    assert fp32["episodes"] == 2 and "per_step_error" not in fp32 and "--reference" not in fp32["command"]
    q = _json(out / "eval" / "qv-w4a8" / "spatial.json")
    assert q["ci95"] == pytest.approx(list(wilson_interval(q["successes"], q["episodes"])))
    assert q["command"][q["command"].index("--reference") + 1].endswith("fp32.onnx")
    err = q["per_step_error"]
    assert err["count"] == sum(e["steps"] for e in q["episode_records"]) and 0 < err["mean"] <= err["p95"] * 10
    assert err["mean"] == pytest.approx(q["action_error"]["mean_abs"], rel=1e-6)
    pooled = _json(out / "eval" / "qv-w4a8" / "pooled.json")
    assert pooled["per_step_error"]["count"] == err["count"] and pooled["episodes"] == 2


def test_results_markdown_and_plots(bench_run):
    out, _ = bench_run
    md = (out / "RESULTS.md").read_text()
    for needle in ("| config | spatial |", "| qv-w4a8 |", "| ort-int4 |", "## Targets", "qvla-compile ",
                   "qvla-eval ", "python -m bench.run"):
        assert needle in md, needle
    summary = _json(out / "summary.json")
    assert {c["name"] for c in summary["configs"]} == set(CONFIGS.split(","))
    assert any(t["target"].startswith("W4 quantized parts") and t["met"] is not None for t in summary["targets"])
    for png in ("success.png", "latency.png", "atm_ohb.png", "logit_std.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, png


def test_resume_skips_valid_stages_and_redoes_changed_ones(run_module, bench_run, tiny_checkpoint):
    out, build = bench_run
    files = {p: p.stat().st_mtime_ns for p in out.rglob("*.json")}
    assert run_module.main(_argv(tiny_checkpoint, out, build) + ["--resume"]) == 0
    same = [p for p in files if p.name != "summary.json"]
    assert all(p.stat().st_mtime_ns == files[p] for p in same), "a valid stage was redone"
    # one episode instead of two: the eval stages' keys change, the export/compile ones do not
    assert run_module.main(_argv(tiny_checkpoint, out, build, episodes=1) + ["--resume"]) == 0
    assert _json(out / "eval" / "qv-w4a8" / "spatial.json")["episodes"] == 1
    assert _json(out / "eval" / "qv-w4a8" / "pooled.json")["episodes"] == 1
    for p in (out / "compile" / "qv-w4a8.json", out / "calib.json", out / "latency.json"):
        assert p.stat().st_mtime_ns == files[p], p


def test_unknown_config_is_a_usage_error(run_module):
    with pytest.raises(SystemExit) as exc:
        run_module.parse_args(["--configs", "fp32,nope"])
    assert exc.value.code == 2


def _int4(name, q):
    return h.make_tensor(name, T.INT4, list(q.shape), q.flatten().tolist())


def test_weight_accounting_counts_int4_scales_and_bias(tmp_path):
    baselines = _bench("baselines")
    k, n = 64, 32
    rng = np.random.default_rng(0)
    q = rng.integers(-8, 8, (k, n)).astype(np.int8)
    inits = [_int4("W4", q), nh.from_array(np.ones(n, np.float32), "sw"), nh.from_array(np.float32(0.1), "sx"),
             nh.from_array(np.uint8(128), "zx"), nh.from_array(np.zeros(n, np.float32), "b"),
             # a second linear in QDQ form: int8 weight DQ -> MatMul -> Add(bias)
             nh.from_array(q, "W8"), nh.from_array(np.ones(n, np.float32), "s8"),
             nh.from_array(np.zeros((n, n), np.float32), "Wf"), nh.from_array(np.zeros(n, np.float32), "b2")]
    nodes = [h.make_node("QuantizeLinear", ["x", "sx", "zx"], ["xq"]), h.make_node("Cast", ["W4"], ["W4i8"], to=T.INT8),
             h.make_node("MatMulIntegerToFloat", ["xq", "W4i8", "sx", "sw", "zx", "", "b"], ["y1"], domain="com.microsoft"),
             h.make_node("DequantizeLinear", ["W8", "s8"], ["W8f"], axis=1), h.make_node("MatMul", ["x", "W8f"], ["t"]),
             h.make_node("Add", ["t", "b2"], ["y2"]), h.make_node("MatMul", ["y2", "Wf"], ["y3"])]
    graph = h.make_graph(nodes, "g", [h.make_tensor_value_info("x", T.FLOAT, [1, k])],
                         [h.make_tensor_value_info(y, T.FLOAT, [1, n]) for y in ("y1", "y3")], inits)
    path = tmp_path / "m.onnx"
    onnx.save(h.make_model(graph, opset_imports=[h.make_opsetid("", 21), h.make_opsetid("com.microsoft", 1)]), path)
    acc = baselines.weight_accounting(path)
    assert acc["quantized_weights"] == 2
    assert acc["quantized_parts_fp32_bytes"] == 2 * (4 * k * n + 4 * n)
    # int4 weight 0.5 B + scales + bias  |  int8 weight 1 B + scales + bias (the float Wf is not quantized)
    assert acc["quantized_parts_bytes"] == (k * n / 2 + 4 * n + 4 * n) + (k * n + 4 * n + 4 * n)
    whole = k * n / 2 + 4 * n + 4 + 1 + 4 * n + k * n + 4 * n + 4 * n * n + 4 * n
    assert acc["model_bytes"] == whole


def test_targets_report_met_missed_and_pending(targets_module):
    def cfg(name, avg=None, err=None, lat=None, part=None, secs=None, ms=None):
        return {"name": name, "latency": {t: {"ratio_to_fp32": lat, "median_ms": ms} for t in ("1", "2")} if lat else {},
                "pooled": {"average_success_rate": avg, "per_step_error": {"mean": err}} if avg is not None else None,
                "compile": {"seconds": secs, "bytes": {"quantized_parts_vs_fp32": part}}}

    summary = {"configs": [cfg("fp32", avg=0.80, lat=1.0, ms=10.0), cfg("qv-w4a8", avg=0.795, err=0.01, lat=0.4, part=0.13,
                                                                           secs=70.0, ms=4.0),
                           cfg("ort-static-w8a8", avg=0.7, err=0.02, lat=2.0, ms=20.0),
                           cfg("duquant-w4a8-all", avg=0.5, err=0.05), cfg("ort-int4", avg=0.78, err=0.009)],
               "calib": None, "scale": None}
    t = {r["target"].split(" (")[0]: r for r in targets_module.targets(summary)}
    by_start = lambda s: next(r for k, r in t.items() if k.startswith(s))  # noqa: E731
    assert by_start("qv-w4a8 chunk latency")["met"] is True
    assert by_start("qv-w8a8 chunk latency")["met"] is None
    assert by_start("qv-w4a8 >= 3x faster")["measured"] == [5.0, 5.0] and by_start("qv-w4a8 >= 3x faster")["met"]
    assert by_start("W4 quantized parts")["met"] is True
    assert by_start("compile of the bundled model")["met"] is False
    assert by_start("qv-w4a8 average success")["measured"] == pytest.approx(-0.5) and by_start("qv-w4a8 average")["met"]
    assert by_start("W4: qv-w4a8 per-step")["met"] is False  # ort-int4's 0.009 < 0.01
    assert math.isclose(by_start("W4: qv-w4a8 per-step")["measured"][0], 0.01)
    assert by_start("best qvla W4A4")["met"] is None and by_start("best qvla `all`")["met"] is None  # not run
    summary["configs"] += [cfg("qv-w4a4", avg=0.70), cfg("qv-w4a4-kf8", avg=0.78), cfg("qv-w4a8-all", avg=0.77)]
    t = {r["target"].split(" (")[0]: r for r in targets_module.targets(summary)}
    best = by_start("best qvla W4A4")
    assert best["met"] is True and best["measured"] == pytest.approx(-2.0) and "qv-w4a4-kf8" in best["detail"]
    assert by_start("best qvla `all`")["met"] is False and by_start("best qvla `all`")["measured"] == pytest.approx(-3.0)
    summary["configs"] += [cfg("qv-w4a8-all-rtn", avg=0.79), cfg("duquant-w4a8-all", avg=0.80)]  # no ATM: not a candidate
    t = {r["target"].split(" (")[0]: r for r in targets_module.targets(summary)}
    assert by_start("best qvla `all`")["met"] is True and "qv-w4a8-all-rtn" in by_start("best qvla `all`")["detail"]
    assert by_start("the fusions leave")["met"] is None  # no unfused row yet
    summary["configs"] += [cfg("qv-w4a8-no-fuse", avg=0.795, err=0.01004)]
    t = {r["target"].split(" (")[0]: r for r in targets_module.targets(summary)}
    assert by_start("the fusions leave")["met"] is True and by_start("the fusions leave")["measured"] == pytest.approx(4e-5)
    summary["configs"][-1] = cfg("qv-w4a8-no-fuse", avg=0.795, err=0.0102)
    t = {r["target"].split(" (")[0]: r for r in targets_module.targets(summary)}
    assert by_start("the fusions leave")["met"] is False


def test_results_of_an_older_model_are_left_out_as_stale(run_module, bench_run, tiny_checkpoint, tmp_path):
    import shutil

    out, build = bench_run
    copy = tmp_path / "results"
    shutil.copytree(out, copy)
    comp = _json(copy / "compile" / "qv-w4a8.json")
    comp["inputs_sha256"]["model"] = "0" * 64  # as if compiled from an earlier export
    (copy / "compile" / "qv-w4a8.json").write_text(json.dumps(comp))
    args = run_module.parse_args(_argv(tiny_checkpoint, copy, build) + ["--stages", "report"])
    summary = _bench("summary").summarize(_bench("context").Bench(args))
    names = {c["name"]: c for c in summary["configs"]}
    assert "qv-w4a8" not in names and names["ort-int4"]["suites"]
    assert "compile/qv-w4a8.json" in summary["stale"] and "eval/qv-w4a8/spatial.json" in summary["stale"]


def test_compile_key_follows_the_compiler_source(tmp_path, monkeypatch):
    """A compiled model is redone when the compiler's code changes (e.g. a default), not otherwise."""
    resume = _bench("resume")
    for sub in ("qvla_compiler", "passes", "bench"):
        (tmp_path / sub).mkdir()
    (tmp_path / "qvla_compiler" / "config.py").write_text("ROTATE = True\n")
    (tmp_path / "passes" / "insert_qdq.py").write_text("pass\n")
    (tmp_path / "passes" / "insert_qdq_test.py").write_text("pass\n")
    (tmp_path / "bench" / "baselines.py").write_text("pass\n")
    monkeypatch.setattr(resume, "REPO", tmp_path)
    monkeypatch.setattr(resume, "BENCH", tmp_path / "bench")

    def digest():
        resume.compiler_digest.cache_clear()
        return resume.compiler_digest()

    try:
        first = digest()
        (tmp_path / "passes" / "insert_qdq_test.py").write_text("changed tests do not count\n")
        assert digest() == first
        (tmp_path / "qvla_compiler" / "config.py").write_text("ROTATE = None\n")
        assert digest() != first
    finally:
        resume.compiler_digest.cache_clear()  # later tests digest the real sources again


def test_compile_key_follows_the_compiler_sub_folders(tmp_path, monkeypatch):
    """The config and the IR helpers live in qvla_compiler/core and qvla_compiler/ir: they count."""
    resume = _bench("resume")
    for sub in ("qvla_compiler/core", "passes", "bench"):
        (tmp_path / sub).mkdir(parents=True)
    (tmp_path / "qvla_compiler" / "core" / "config.py").write_text("ROTATE = True\n")
    (tmp_path / "bench" / "baselines.py").write_text("pass\n")
    monkeypatch.setattr(resume, "REPO", tmp_path)
    monkeypatch.setattr(resume, "BENCH", tmp_path / "bench")
    try:
        resume.compiler_digest.cache_clear()
        first = resume.compiler_digest()
        (tmp_path / "qvla_compiler" / "core" / "config.py").write_text("ROTATE = None\n")
        resume.compiler_digest.cache_clear()
        assert resume.compiler_digest() != first
    finally:
        resume.compiler_digest.cache_clear()


def test_eval_lanes_balance_denoising_steps(eval_stage):
    c = _bench("configs").CONFIGS
    lanes = eval_stage.eval_lanes([c["fp32"], c["qv-w4a8"], c["fp32-s16"], c["qv-w4a8-s16"], c["qv-w8a8"]], 2)
    assert [eval_stage.eval_cost(c[n]) for n in ("fp32", "qv-w4a8", "fp32-s16", "qv-w4a8-s16")] == [4, 8, 16, 32]
    loads = [sum(map(eval_stage.eval_cost, lane)) for lane in lanes]
    assert sorted(loads) == [32, 36] and sum(map(len, lanes)) == 5
    assert eval_stage.eval_lanes([c["fp32"]], 2) == [[c["fp32"]]]


@pytest.mark.parametrize("spread", [("--jobs", "2"), ("--ray",)], ids=["jobs", "ray"])
def test_eval_spread_over_workers_writes_the_same_results(run_module, bench_run, tiny_checkpoint, tmp_path, spread):
    """--jobs 2 (two processes) and --ray (a local Ray instance, a worker per core) re-create deleted
    results exactly as one process does (same seeds, same keys)."""
    import shutil

    if spread[0] == "--ray":
        pytest.importorskip("ray")
    out, shared_build = bench_run
    results = {}
    for name, extra in (("one", ["--jobs", "1"]), ("spread", list(spread))):
        copy, build = tmp_path / f"results-{name}", tmp_path / f"build-{name}"  # own models and error files
        shutil.copytree(out, copy)
        shutil.copytree(shared_build, build)
        for n in ("qv-w4a8", "ort-int4"):
            (copy / "eval" / n / "spatial.json").unlink()
            (copy / "eval" / n / "pooled.json").unlink()
        argv = _argv(tiny_checkpoint, copy, build) + ["--stages", "eval", "--resume", *extra]
        try:
            assert run_module.main(argv) == 0
        finally:
            if spread[0] == "--ray":
                import ray

                ray.shutdown()
        results[name] = {n: _json(copy / "eval" / n / "spatial.json") for n in ("qv-w4a8", "ort-int4")}
        assert all((copy / "eval" / n / "pooled.json").exists() for n in results[name])
    for n, one in results["one"].items():
        two = results["spread"][n]
        # keys differ only through the two build folders' paths; the episodes must not
        assert two["successes"] == one["successes"] and two["episode_records"] == one["episode_records"]
        assert two["per_step_error"]["mean"] == pytest.approx(one["per_step_error"]["mean"], rel=1e-6)
        np.testing.assert_array_equal(np.load(tmp_path / "build-spread" / "eval" / f"{n}.spatial.npy"),
                                      np.load(tmp_path / "build-one" / "eval" / f"{n}.spatial.npy"))


def test_committed_results_keep_their_commands_and_keys(run_module, monkeypatch):
    """For every committed result in bench/results/, the stage code builds the very command it
    records from docs/benchmarks.md's benchmark command, and the resume key of that command and the recorded
    input hashes is the recorded key: a resumed run counts it as done when its inputs are the same."""
    from bench import stage_calib, stage_compile, stage_eval, stage_export, stage_latency
    from bench.configs import CONFIGS
    from bench.context import Bench
    from bench.resume import pool_key, read_json, stage_key

    results = REPO / "bench" / "results"
    monkeypatch.setattr(Path, "mkdir", lambda *a, **k: None)  # the benchmark command's --out and --build, not created here
    args = run_module.parse_args(["--episodes", "100", "--suites", "all", "--checkpoint",
                                  str(REPO / "models" / "checkpoints" / "vla.pt"), "--resume", "--jobs", "2"])
    b = Bench(args)
    for steps in (None, 8, 16):
        e = read_json(results / f"export.s{steps or 'default'}.json")
        assert e["command"] == stage_export.export_command(b, steps)
        assert stage_key(e["command"], {"checkpoint": e["checkpoint_sha256"]}) == e["key"]
    c = read_json(results / "calib.json")
    assert c["command"] == stage_calib.calib_command(b)
    assert stage_key(c["command"], {"model": c["model_sha256"]}) == c["key"]
    for config in CONFIGS.values():
        if not (results / "eval" / config.name).is_dir():  # a config added since the committed run
            continue
        if config.kind != "fp32":
            comp = read_json(results / "compile" / f"{config.name}.json")
            assert comp["command"] == stage_compile.compile_command(b, config)
            assert stage_key(comp["command"], comp["inputs_sha256"]) == comp["key"], config.name
        parts = {s: read_json(results / "eval" / config.name / f"{s}.json") for s in args.suites}
        for suite, v in parts.items():
            assert v["command"] == stage_eval.eval_command(b, config, suite)
            assert stage_key(v["command"], v["inputs_sha256"]) == v["key"], (config.name, suite)
        assert pool_key(args.suites, parts) == read_json(results / "eval" / config.name / "pooled.json")["key"]
    # The latency stage's results: current (`python -m bench.run`, bench/timing.py's protocol in the key),
    # or recorded before both (`python bench/run.py`, one run): then their keys are not the current
    # ones and a resumed run re-times them (and re-profiles the breakdown); their rows stay in the tables.
    legacy = lambda command: ["python", "bench/run.py", *command[3:]]  # noqa: E731
    bd = read_json(results / "latency_breakdown.json")
    bd_command = stage_latency.breakdown_command(bd["rows"])
    bd_key = lambda command: stage_key(command + ["breakdown", str(bd["reps"])], bd["inputs_sha256"])  # noqa: E731
    if bd["command"] == bd_command:
        assert bd["key"] == bd_key(bd_command)
    else:
        assert bd["command"] == legacy(bd_command) and bd["key"] == bd_key(legacy(bd_command)) != bd_key(bd_command)
    lat = read_json(results / "latency.json")
    timed = [n for n in CONFIGS if any(r["config"] == n for r in lat["rows"])]  # configs added since are not in it
    command = stage_latency.latency_command(timed, 40, [1, 2])
    current = stage_key(command, lat["inputs_sha256"] | stage_latency.LATENCY_SESSION_CONFIG | stage_latency.PROTOCOL)
    if "protocol" in lat:
        assert lat["command"] == command and lat["key"] == current
    else:
        # timed before its session config entered the key (2fba24f) or since, in either case re-timed
        assert lat["command"] == legacy(command) and lat["key"] != current
        assert lat["key"] in (stage_key(legacy(command), lat["inputs_sha256"] | stage_latency.LATENCY_SESSION_CONFIG),
                              stage_key(legacy(command), lat["inputs_sha256"]))


def test_resume_redoes_a_step_whose_artifact_is_not_the_recorded_file(tmp_path):
    """A key covers a step's inputs, not the code that made its output: a model left in --build by
    other code (an older exporter) must not pass for the recorded one."""
    from bench.resume import done, sha256, stage_key

    model, result = tmp_path / "fp32.onnx", tmp_path / "export.json"
    model.write_bytes(b"the recorded export")
    key = stage_key(["qvla-export", "-o", str(model)], {})
    result.write_text(json.dumps({"key": key, "model_sha256": sha256(model)}))
    assert done(True, result, key, [(model, "model_sha256")]) is not None
    assert done(True, result, key, [model]) is not None
    model.write_bytes(b"another exporter's bytes")
    assert done(True, result, key, [(model, "model_sha256")]) is None
    assert done(True, result, key, [model]) is not None  # presence alone cannot tell


@pytest.mark.parametrize("results", ["", "mt10"], ids=["tabletop", "mt10"])
def test_readme_benchmark_table_is_the_committed_results(report_module, results):
    """README's tables are `bench/report.py`'s readme_table of the committed summary.json files
    (the tabletop's and MT10's), row for row; a legend line above a table (MT10's task names) may
    be wrapped in the README's prose."""
    summary = json.loads((REPO / "bench" / "results" / results / "summary.json").read_text())
    lines = report_module.readme_table(summary)
    first_row = next(i for i, line in enumerate(lines) if line.startswith("|"))
    readme = (REPO / "README.md").read_text()
    assert "\n".join(lines[first_row:]) in readme
    for legend in filter(None, lines[:first_row]):
        assert " ".join(legend.split()) in " ".join(readme.split())


@pytest.mark.parametrize("results", ["", "mt10"], ids=["tabletop", "mt10"])
def test_committed_benchmark_is_fresh_and_complete(results):
    """The committed summary.json lists no stale result, and every row of the benchmark (bench/configs.py:
    CONFIGS, or MT10_CONFIGS) is evaluated on every suite by its current model, pooled, and timed at 1
    and 2 threads by the latency stage (issue 36: no table cell is a dash)."""
    from bench.configs import CONFIGS, MT10_CONFIGS

    summary = json.loads((REPO / "bench" / "results" / results / "summary.json").read_text())
    assert summary["stale"] == []
    rows = {c["name"]: c for c in summary["configs"]}
    expected = MT10_CONFIGS if results == "mt10" else tuple(CONFIGS)
    missing = [name for name in expected if name not in rows]
    assert not missing, f"rows without any current result: {missing}"
    for name in expected:
        row = rows[name]
        assert sorted(row["suites"]) == sorted(summary["suites"]), f"{name}: evaluated on {sorted(row['suites'])}"
        assert row["pooled"] is not None, f"{name}: no pooled result"
        assert sorted(row["latency"]) == ["1", "2"], f"{name}: latency at threads {sorted(row['latency'])}"
        if row["kind"] != "fp32" and name != "qv-w4a8" and row["steps"] == rows["qv-w4a8"]["steps"]:
            assert row["paired_default"]["reference"] == "qv-w4a8", f"{name}: no paired test against the default"


def test_attention_drift_reads_the_compile_reports_logit_std(report_module):
    entry = {"logit_std": {"q0": {"teacher": [2.0, 1.0], "student": [1.9, 1.1], "student_atm": [2.0, 1.05]}},
             "atm": {"q0": [1.0526, 1.0]}, "ohb": {"o0": 1.0, "o1": 0.97}}
    d = report_module.attention_drift(entry)
    assert d["mean_before"] == pytest.approx(0.025) and d["abs_before"] == pytest.approx(0.075)
    assert d["max_before"] == pytest.approx(0.1) and d["abs_after"] == pytest.approx(0.025)
    assert (d["alphas_moved"], d["alphas"], d["betas_moved"], d["betas"]) == (1, 2, 1, 2)
    assert report_module.attention_drift({}) is None


def test_mujoco_version_comparison_tables_each_version_and_says_whether_episodes_match():
    from bench.mujoco_versions import markdown

    def run(version, steps):
        return {"mujoco": version, "tasks": [{"task": "reach-v3", "successes": 2, "episodes": 2, "steps": steps},
                                             {"task": "push-v3", "successes": 1, "episodes": 2, "steps": [90, 500]}]}

    same = markdown([run("4.2.0", [40, 50]), run("3.3.0", [40, 50])], "python bench/mujoco_versions.py ...")
    assert "| reach-v3 | 2/2, 45.0 | 2/2, 45.0 |" in same and "| all | 3/4 | 3/4 |" in same
    assert same.rstrip().endswith("yes.")
    assert markdown([run("4.2.0", [40, 50]), run("3.3.0", [41, 50])], "cmd").rstrip().endswith("no.")


def test_real_latency_fixes_an_input_at_the_first_samples_value_and_keeps_each_graphs_run(tmp_path):
    from bench.real_latency import qvla_variants, render

    calib = tmp_path / "g.calib.npz"
    np.savez(calib, x=np.ones((3, 4), np.float32), embodiment_id=np.array([7, 2, 5], np.int64))
    variants = qvla_variants(tmp_path / "g.onnx", calib, tmp_path, fixed=("embodiment_id",))
    args = variants["qvla-w4a8-fixed"]
    assert args[args.index("--fix-input") + 1] == "embodiment_id=7"
    with np.load(args[args.index("--calib") + 1]) as data:  # every sample holds the fixed value
        assert data["embodiment_id"].tolist() == [7, 7, 7] and data["x"].shape == (3, 4)
    assert "qvla-w4a8-fixed" not in qvla_variants(tmp_path / "g.onnx", calib, tmp_path, fixed=())
    fixed = Path(args[args.index("--calib") + 1])
    written = fixed.stat().st_mtime_ns
    qvla_variants(tmp_path / "g.onnx", calib, tmp_path, fixed=("embodiment_id",))
    assert fixed.stat().st_mtime_ns == written  # current: not rewritten (nor its variant rebuilt)

    def graph(isa, ms):
        row = {"census": None, "file_mb": 1.0, "memory": {"session_mb": 2.0}}
        return {"variants": {"fp32": row}, "latency": {"1": {"fp32": {"median_ms": ms, "ratio": 1.0}}},
                "float_linears": 3, "timed_together": True, "profile_1t": {},
                "run": {"command": f"run on {isa}", "cpu": {"machine": "x86_64", isa: True},
                        "onnxruntime": "1.32.0", "rounds": 5}}

    text = render({"graphs": {"a": graph("avx512_vnni", 10.0), "b": graph("avx2", 20.0)}, "skipped": {}})
    a, b = text.split("## a")[1].split("## b")
    assert "run on avx512_vnni" in a and "run on avx2" in b and "| fp32 | 1 (20 ms)" in b


def test_real_latency_covers_the_full_denoise_steps_and_the_loops_and_names_each_export(tmp_path, capsys):
    """Each default graph is a file bench.real_graphs writes (POLICY-SCALE-KIND); a missing one is
    skipped with the command that exports it."""
    from bench.real_graphs.policies import POLICIES
    from bench.real_latency import FIXED_INPUTS, GRAPHS, export_command, main

    assert {g.rsplit("-", 2)[0] for g in GRAPHS} == set(POLICIES)
    assert {g.split("-", 1)[1] for g in GRAPHS} == {"full-denoise", "reduced-loop"}
    assert export_command("pi05-full-denoise") == "python -m bench.real_graphs --policy pi05 --full"
    assert export_command("groot-reduced-loop") == "python -m bench.real_graphs --policy groot --graph loop"
    assert set(FIXED_INPUTS) == {"groot-full-denoise", "groot-reduced-loop"}
    out = tmp_path / "res" / "real_latency"
    assert main(["--workdir", str(tmp_path), "--graphs", "smolvla-reduced-loop", "--out", str(out)]) == 0
    assert (f"run python -m bench.real_graphs --policy smolvla --graph loop --workdir {tmp_path} first"
            in out.with_suffix(".md").read_text())


def test_real_latency_measures_qvla_beside_nncf_and_openvino_on_one_graph(gr00t_dynamo_onnx, tmp_path):
    """One small graph through the whole measurement: the qvla build and NNCF's in ORT, and OpenVINO
    running FP32, qvla's and NNCF's files; every row has a latency, a session size and an error
    against FP32 (FP32's own 0), and only ORT rows have an ORT census."""
    pytest.importorskip("openvino")
    pytest.importorskip("nncf")
    import tiny_vla

    from bench.real_latency import OPENVINO_VARIANTS, measure_graph, render

    calib = tmp_path / "g.calib.npz"
    np.savez(calib, **tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=4, seed=1))
    only = {"qvla-w8a8", "nncf-int8", "ov-fp32", "ov-nncf-int8", "ov-qvla-w4a8-no-fuse"}  # its base not built: no OV row
    g = measure_graph(Path(gr00t_dynamo_onnx), calib, tmp_path / "work", [1], 3, only=only)
    rows = g["variants"]
    assert set(rows) == {"fp32", "qvla-w8a8", "nncf-int8", "ov-fp32", "ov-nncf-int8"}
    assert rows["ov-fp32"]["runtime"] == "openvino" and rows["ov-nncf-int8"]["path"] == rows["nncf-int8"]["path"]
    assert rows["fp32"]["error_relative"] == 0 and 0 < rows["qvla-w8a8"]["error_relative"] < 0.2
    assert rows["ov-fp32"]["error_relative"] < 1e-3 < rows["nncf-int8"]["error_relative"]
    assert all(rows[n]["census"] is None for n in ("fp32", "ov-fp32", "ov-nncf-int8"))
    assert rows["qvla-w8a8"]["census"]["weights_on_integer_kernel"] > 0
    assert set(g["latency"][1]) == set(rows) and "ov-qvla-w4a8-no-fuse" in g["not_run"] and set(OPENVINO_VARIANTS) - set(rows) == {"ov-qvla-w4a8-no-fuse"}
    text = render({"graphs": {"g": {**json.loads(json.dumps(g, default=str)),
                                    "run": {"command": "cmd", "cpu": {"machine": "x86_64"}, "onnxruntime": "x", "rounds": 3}}},
                   "skipped": {}})
    assert "| ov-fp32 | " in text and "| fp32 | 1 (" in text


def test_real_latency_keeps_each_builds_seconds_beside_its_file(tmp_path):
    from bench.real_latency import _timed_build

    model = tmp_path / "m.onnx"
    assert _timed_build(model, lambda: False, "fails") is None and not list(tmp_path.iterdir())
    seconds = _timed_build(model, lambda: model.write_bytes(b"built"), "builds")
    assert seconds is not None and seconds >= 0
    assert _timed_build(model, lambda: pytest.fail("rebuilt"), "builds") == seconds  # reused with its seconds
    (tmp_path / "m.onnx.build.json").unlink()
    assert _timed_build(model, lambda: pytest.fail("rebuilt"), "builds") is None  # built before records existed


def test_mt10_benchmark_runs_the_stages_on_mt10_and_reports_each_task(run_module, tmp_path):
    """--benchmark mt10: the buffer from MT10 rollouts, the one mt10 suite (episode i: task i mod 10),
    a per-task table and MT10's targets; its defaults keep it out of the tabletop results."""
    pytest.importorskip("metaworld")
    from qvla_compiler.models.train import vocabulary_for
    from qvla_compiler.models.vla import save_checkpoint
    from qvla_compiler.runtime.envs import suite_instructions
    from test_model import random_model, tiny_config

    vocab = vocabulary_for(suite_instructions("mt10"))
    ckpt = tmp_path / "vla-mt10.pt"
    save_checkpoint(ckpt, random_model(tiny_config(vocab_size=len(vocab), vocab=vocab)))
    defaults = run_module.parse_args(["--benchmark", "mt10", "--checkpoint", str(ckpt)])
    assert (defaults.suites, defaults.episodes) == (["mt10"], 500) and "scale" not in defaults.stages
    assert Path(defaults.out) == REPO / "bench" / "results" / "mt10"
    from bench.configs import MT10_CONFIGS  # the rows, not every tabletop ablation

    assert defaults.configs == list(MT10_CONFIGS) and defaults.configs[0] == "fp32"
    assert run_module.parse_args(["--benchmark", "tabletop"]).configs == list(_bench("configs").CONFIGS)
    out, build = tmp_path / "results", tmp_path / "build"
    assert run_module.main(["--benchmark", "mt10", "--checkpoint", str(ckpt), "--configs", "fp32,qv-w4a8",
                            "--episodes", "10", "--max-steps", "6", "--calib-samples", "8", "--calib-per-task", "1",
                            "--latency-reps", "2", "--latency-threads", "1", "--out", str(out), "--build", str(build),
                            "--stages", "export,calib,compile,eval,report"]) == 0
    calib = _json(out / "calib.json")["command"]
    assert calib[calib.index("--suite") + 1] == "mt10"
    result = _json(out / "eval" / "qv-w4a8" / "mt10.json")
    # the finished shards a stopped run would resume from (runtime/fanout.py ShardStore)
    assert sorted(p.name for p in (build / "eval-shards" / "qv-w4a8.mt10").iterdir()) == ["mt10.0-9.pkl"]
    assert len(result["tasks"]) == 10 and [r["task"] for r in result["episode_records"]] == list(range(10))
    summary = _json(out / "summary.json")
    assert summary["benchmark"] == "mt10" and summary["suites"] == ["mt10"]
    assert [t["target"].split()[0] for t in summary["targets"]] == ["FP32", "FP32:", "qv-w4a8", "qv-w8a8"]
    results = (out / "RESULTS.md").read_text()
    assert "### mt10: success per task" in results and "7 = insert the peg into the hole from the side" in results
    rows = [line for line in results.splitlines() if line.startswith("| qv-w4a8 | ") and line.count("/") >= 10]
    assert rows, results
    from bench.report import readme_table  # README's MT10 table: one column per task, the paired test

    table = readme_table(summary)
    assert table[0].startswith("Tasks: 0 = reach the goal; 1 = push the puck") and len(table) == 4 + 2
    cells = [c.strip() for c in table[-1].split("|")[1:-1]]
    assert cells[0] == "qv-w4a8" and cells[1:11] == [f"{result['tasks'][str(t)]['successes']}/1" for t in range(10)]
    assert cells[11].startswith(f"{100 * result['success_rate']:.1f} [") and ", p = " in cells[13]


def test_scale_sweeps_float_remainder_model_and_its_slope(tmp_path):
    """bench.scale --sweep (bench/scale_sweep.py): the float-remainder graph is valid ONNX with the
    asked-for tail, its buffer matches its input, and the fitted slope of a linear series is 1."""
    scale = _bench("scale_sweep")
    model, buffer = tmp_path / "m.onnx", tmp_path / "m.npz"
    nodes = scale.float_remainder_model(50, model, buffer)
    proto = onnx.load(str(model))
    onnx.checker.check_model(proto)
    assert nodes == len(proto.graph.node) and sum(n.name.startswith("tail") for n in proto.graph.node) == 50
    assert np.load(buffer)["noise"].shape == (scale.CALIB_SAMPLES, 8, 32)
    rows = [{"nodes": n, "cpu_seconds": 0.002 * n, "rc": 0} for n in (1000, 2000, 5000, 20000)]
    fit = scale._fit(rows, "cpu_seconds")
    assert fit["loglog_slope"] == pytest.approx(1.0) and fit["seconds_per_1000_nodes"] == pytest.approx(2.0)
