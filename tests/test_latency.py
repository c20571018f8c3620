"""Latency apart from the closed loop (runtime/latency.py), the demo's latency block, and the latency
protocol of the benchmarks (bench/timing.py)."""

import json

import numpy as np
import onnx_ir as ir
import pytest

from qvla_compiler.models.demo import print_latency
from qvla_compiler.runtime.latency import INT8_FLAGS, cpu_int8_features, interleaved_latency
from ir_testing import linear_graph


def _models(tmp_path):
    paths = {}
    for name, n in (("small", 16), ("large", 256)):
        model, _ = linear_graph(k=256, n=n)
        paths[name] = tmp_path / f"{name}.onnx"
        ir.save(model, paths[name])
    return paths


def test_interleaved_latency_reports_every_model_against_the_first(tmp_path):
    rows = interleaved_latency(_models(tmp_path), {"x": np.ones((4, 8, 256), np.float32)}, rounds=5)
    assert list(rows) == ["small", "large"] and rows["small"]["ratio"] == 1.0
    for r in rows.values():
        assert 0 < r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]


def test_one_model_times_in_onnx_runtime_and_in_openvino(tmp_path):
    """The peer runtime in the same interleaved run: (path, "openvino") beside plain paths."""
    pytest.importorskip("openvino")
    paths = _models(tmp_path)
    rows = interleaved_latency({"ort": paths["large"], "ov": (paths["large"], "openvino")},
                               {"x": np.ones((4, 8, 256), np.float32)}, rounds=3)
    assert list(rows) == ["ort", "ov"] and all(r["median_ms"] > 0 for r in rows.values())
    with pytest.raises(ValueError, match="runtime must be"):
        interleaved_latency({"x": (paths["large"], "tvm")}, {"x": np.ones((4, 8, 256), np.float32)})


def test_cpu_features_name_every_int8_flag():
    features = cpu_int8_features()
    assert set(INT8_FLAGS) <= set(features) and all(isinstance(features[f], bool) for f in INT8_FLAGS)


def test_demo_prints_latency_with_the_cpu_features(tmp_path, capsys):
    buffer = tmp_path / "calib.npz"
    np.savez(buffer, x=np.ones((3, 8, 256), np.float32))
    out = print_latency(_models(tmp_path), buffer, rounds=3)
    text = capsys.readouterr().out
    assert "int8 dot product" in text and "small" in text and "(x1.00)" in text
    assert set(out) == {1, 2}


# The latency protocol (bench/timing.py) on synthetic timings: known medians, intervals and orders.

def test_paired_rounds_rotates_the_order_and_pairs_the_rounds():
    from qvla_compiler.runtime.latency import paired_rounds

    calls, clock = [], [0.0]
    cost = {"a": 1.0, "b": 2.0, "c": 4.0}

    def model(name):
        def call(feed):
            calls.append((name, feed))
            clock[0] += cost[name]
        return call

    times = paired_rounds({n: model(n) for n in cost}, rounds=4, feed="x", warmup=1, clock=lambda: clock[0])
    order = [n for n, _ in calls]
    assert order[:3] == ["a", "b", "c"]  # warm-up, untimed
    assert order[3:] == ["a", "b", "c", "b", "c", "a", "c", "a", "b", "a", "b", "c"]
    assert all(feed == "x" for _, feed in calls)
    assert times == {"a": [1.0] * 4, "b": [2.0] * 4, "c": [4.0] * 4}
    calls.clear()
    paired_rounds({n: model(n) for n in cost}, rounds=2, feed="x", warmup=0, order="fixed", clock=lambda: clock[0])
    assert [n for n, _ in calls] == ["a", "b", "c"] * 2
    with pytest.raises(ValueError, match="order must be"):
        paired_rounds({}, 1, order="random")


def _runs(model_ms, ref_ms=10.0):
    """One `paired_rounds`-like dict a run: seconds of fp32 (ref_ms each round) and of q."""
    return [{"fp32": [ref_ms / 1e3] * len(ms), "q": [m / 1e3 for m in ms]} for ms in model_ms]


def test_a_row_is_the_median_of_run_medians_with_range_bootstrap_interval_and_hull():
    from bench.timing import summarize_runs

    # per-round ratios: run 1 all 0.5, run 2 0.6, run 3 0.7 (fp32 10 ms every round)
    rows = summarize_runs(_runs([[5.0] * 9, [6.0] * 9, [7.0] * 9]), "fp32")
    q = rows["q"]
    assert q["ratio"] == 0.6 and q["ratio_range"] == [0.5, 0.7] and q["run_ratios"] == [0.5, 0.6, 0.7]
    assert q["median_ms"] == 6.0 and q["ms_range"] == [5.0, 7.0] and (q["runs"], q["rounds"], q["vs"]) == (3, 9, "fp32")
    lo, hi = q["ratio_ci95"]
    assert 0.5 <= lo <= 0.6 <= hi <= 0.7 and q["interval"] == [0.5, 0.7]  # the hull: here the range
    assert rows["fp32"]["ratio"] == 1.0 and rows["fp32"]["interval"] == [1.0, 1.0]
    # the same ratio in every round of every run: no spread at all
    flat = summarize_runs(_runs([[8.0] * 5] * 3), "fp32")["q"]
    assert flat["ratio"] == 0.8 and flat["ratio_range"] == [0.8, 0.8] and flat["ratio_ci95"] == [0.8, 0.8]
    # runs that agree but rounds that scatter: the bootstrap interval is wider than the range
    scatter = summarize_runs(_runs([[4.0, 6.0, 8.0, 10.0, 12.0]] * 3), "fp32")["q"]
    assert scatter["ratio_range"] == [0.8, 0.8] and scatter["interval"] == scatter["ratio_ci95"]
    assert scatter["ratio_ci95"][0] < 0.8 < scatter["ratio_ci95"][1]


def test_bootstrap_interval_of_a_median_matches_its_order_statistics():
    from bench.timing import bootstrap_median_ci

    lo, hi = bootstrap_median_ci(np.arange(101.0))
    assert 37 <= lo <= 43 and 57 <= hi <= 63  # the 95% order-statistic interval of the median: ranks 40 / 60
    assert bootstrap_median_ci(np.arange(101.0)) == [lo, hi]  # seeded: reproducible from the stored rounds


def test_each_model_against_its_own_reference():
    from bench.timing import summarize_runs

    runs = [{"fp32": [0.010] * 3, "fp32-s8": [0.020] * 3, "q": [0.005] * 3, "q-s8": [0.015] * 3, "x": [0.001] * 3}]
    rows = summarize_runs(runs, {"fp32": "fp32", "q": "fp32", "fp32-s8": "fp32-s8", "q-s8": "fp32-s8", "x": None})
    assert (rows["q"]["ratio"], rows["q-s8"]["ratio"], rows["q-s8"]["vs"]) == (0.5, 0.75, "fp32-s8")
    assert "ratio" not in rows["x"] and rows["x"]["vs"] is None and rows["x"]["median_ms"] == 1.0


def test_a_difference_is_stated_only_where_the_intervals_do_not_overlap():
    from bench.timing import cell, differs

    a, b, c = {"ratio": 0.65, "interval": [0.6, 0.7]}, {"ratio": 0.75, "interval": [0.72, 0.8]}, {"ratio": 0.7, "interval": [0.69, 0.8]}
    assert differs(a, b) and differs(b, a)
    assert not differs(a, c) and not differs(c, a) and not differs(b, c)
    assert not differs(a, {"interval": [0.7, 0.9]})  # touching is overlapping
    assert cell(a) == "0.650 [0.600, 0.700]" and cell(None) == "-" and cell({"ratio": 0.9}) == "0.900"


def test_measure_makes_fresh_sessions_every_run_and_records_the_load():
    from bench.timing import measure, others_cores, protocol_text

    made = []

    def make_calls(threads):
        made.append(threads)
        return {"fp32": lambda: None, "q": lambda: None}

    result = measure(make_calls, "fp32", [1, 2], runs=3, rounds=4, warmup=0)
    assert made == [1, 2, 1, 2, 1, 2]  # one fresh set a run, the thread counts in turn
    assert set(result["rows"]) == {1, 2} and result["rows"][1]["fp32"]["ratio"] == 1.0
    assert all(len(result["runs"][t]) == 3 and len(result["runs"][t][0]["rounds_ms"]["q"]) == 4 for t in (1, 2))
    assert {"others", "load1", "cpus"} <= set(result["runs"][1][0]["load"])
    assert result["protocol"]["runs"] == 3 and "rotated by one a round" in protocol_text(result["protocol"])
    assert len(others_cores(result["runs"])) == 6  # one a run and thread count (Linux: /proc/stat)
    text = protocol_text(result["protocol"], [0.5, 1.25], "warning: busy")
    assert "Other processes used 0.50-1.25 cores" in text and text.endswith("Warning: busy.")
    with pytest.raises(ValueError):
        measure(make_calls, "fp32", [1], runs=0)


def _timed(names, threads=(1, 2)):
    """`measure`'s result on a synthetic clock: the i-th name's call takes 10 (i + 1) ms, FP32 first."""
    from bench.timing import measure

    clock = [0.0]

    def make_calls(threads):
        return {n: (lambda ms=10.0 * (i + 1): clock.__setitem__(0, clock[0] + ms / 1e3)) for i, n in enumerate(names)}

    return measure(make_calls, names[0], threads, rounds=3, warmup=0, clock=lambda: clock[0])


def test_fuse_latency_and_openvino_peer_render_the_intervals_and_state_differences_by_them():
    from bench import fuse_latency, openvino_peer
    from bench.timing import cpu_record

    names = ["fp32", "qvla-w4a8", "qvla-w4a8-fused"]
    timed = _timed(names)
    assert timed["rows"][1]["qvla-w4a8"]["ratio"] == 2.0 and timed["rows"][1]["qvla-w4a8"]["interval"] == [2.0, 2.0]
    result = {"command": "python -m bench.fuse_latency", "cpu": cpu_record(), "revision": "r", "onnxruntime": "x",
              "protocol": timed["protocol"], "busy_warning": None, "variants": {n: {"path": n} for n in names},
              "latency": {str(t): r for t, r in timed["rows"].items()}, "runs": timed["runs"], "feeds": "f",
              "action_error": {}}
    md = fuse_latency.render(result)
    assert "| qvla-w4a8 | 20.00 ms, 2.000 [2.000, 2.000] |" in md and "Protocol (bench/timing.py): 3 runs" in md
    assert "qvla-w4a8-fused differs from qvla-w4a8" in md and f"class {cpu_record()['class']}" in md

    keys = ["fp32/ort", "qvla-w4a8/ort", "nncf-int8/ort"]
    timed = _timed(keys, threads=(1,))
    latency = {"1": {k: {**r, "x_ort_fp32": r["ratio"]} for k, r in timed["rows"][1].items()}}
    models = {k.split("/")[0]: {"command": "c", "file_bytes": 2**20, "quantized_weights": 1,
                                "ort_weights_on_integer_kernel": None} for k in keys}
    err = {k: {"per_step_mean": 0.01, "per_step_p95": 0.02, "relative": 0.1} for k in keys}
    r = {"command": "python -m bench.openvino_peer", "cpu": cpu_record(), "versions": {"onnxruntime": "x", "openvino": "y", "nncf": "z"},
         "openvino_device": {"name": "cpu", "default_inference_precision_hint": "f32"}, "load_average_before": [1.0],
         "load_average_after": [1.0], "rounds": 3, "threads": [1], "feeds": {"path": "f", "samples": 4, "command": "c"},
         "models": models, "session_info": {k: {} for k in keys}, "latency": latency, "error_vs_ort_fp32": err,
         "protocol": timed["protocol"], "busy_warning": None, "rounds_ms": {"1": timed["runs"][1]},
         "fastest": {"1": openvino_peer.fastest(latency, models)["1"]}}
    md = openvino_peer.render(r)
    assert "| qvla-w4a8 | ONNX Runtime | f32 | 20.00 (2.000 [2.000, 2.000]) |" in md and "[its interval]" in md
    assert "- 1 thread(s): qvla-w4a8/ort 20.00 ms (2.000 [2.000, 2.000]) vs fp32/ort 10.00 ms" in md and ": slower;" in md


def test_runs_of_several_processes_pool_into_one_row():
    """append_runs: an earlier process's result, read back from its JSON, and this one's: the range
    spans both processes' runs (a load change between them shows), the rounds kept."""
    from bench.timing import append_runs, measure

    def timed(q_ms):
        clock = [0.0]
        step = lambda ms: (lambda: clock.__setitem__(0, clock[0] + ms / 1e3))  # noqa: E731
        return measure(lambda t: {"fp32": step(10.0), "q": step(q_ms)}, "fp32", [1], rounds=4, warmup=0,
                       clock=lambda: clock[0])

    first = json.loads(json.dumps(timed(5.0)))  # as a results file holds it: thread counts as strings
    both = append_runs(first, timed(7.0), "fp32")
    q = both["rows"][1]["q"]
    assert (q["runs"], both["protocol"]["runs"], both["protocol"]["processes"]) == (6, 6, 2)
    assert q["ratio_range"] == [0.5, 0.7] and q["run_ratios"] == [0.5] * 3 + [0.7] * 3 and len(both["runs"][1]) == 6
    with pytest.raises(ValueError, match="other models"):
        append_runs(first, measure(lambda t: {"fp32": lambda: None}, "fp32", [1], rounds=4, warmup=0), "fp32")


def test_readme_states_the_bundled_latency_from_the_benchmarks_summary():
    """README's bundled latency sentence: each ratio and interval is the latency stage's, from
    bench/results/summary.json (the median of the runs' ratios [their interval]), on the CPU it records."""
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    readme = " ".join((repo / "README.md").read_text().split())
    summary = json.loads((repo / "bench" / "results" / "summary.json").read_text())
    rows = {c["name"]: c for c in summary["configs"]}
    assert summary["latency_cpu"]["class"] == "vnni" and "AVX512-VNNI AMD EPYC" in readme

    def cell(name: str, threads: str) -> str:
        row = rows[name]["latency"][threads]
        lo, hi = row["interval"]
        return f"{row['ratio_to_fp32']:.3f}x [{lo:.3f}, {hi:.3f}]"

    for name, label in (("qv-w4a8", "the default W4A8 runs at"), ("qv-w4a8-no-fuse", "`--no-fuse`"),
                        ("qv-w4a8-memory", "memory-first"), ("qv-w4a8-all", "ATM and OHB active) runs at")):
        assert f"{label} {cell(name, '1')} / {cell(name, '2')}" in readme, name
