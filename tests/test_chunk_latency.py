"""bench/chunk_latency.py: its build specs, the target verdict and the results table (pure), and one
whole run on the tiny SmolVLA of tests/lerobot_tiny.py (skips without LeRobot)."""

from __future__ import annotations

import json

import pytest

from bench import chunk_latency as cl


def test_a_build_names_a_file_per_graph_by_its_name_or_explicitly(tmp_path):
    assert cl.parse_build("w4a8=prefix.w4a8.onnx,denoise.w4a8.onnx", tmp_path) == (
        "w4a8", {"prefix": tmp_path / "prefix.w4a8.onnx", "denoise": tmp_path / "denoise.w4a8.onnx"})
    assert cl.parse_build("x=prefix:a/p.onnx,denoise:/abs/d.onnx", tmp_path) == (
        "x", {"prefix": tmp_path / "a/p.onnx", "denoise": cl.Path("/abs/d.onnx")})
    assert cl.parse_build("one=chunk.onnx", tmp_path) == ("one", {"chunk": tmp_path / "chunk.onnx"})
    for bad in ("w4a8", "fp32=", "=prefix.onnx", "x=vision.onnx", "x=prefix.a.onnx,prefix.b.onnx", "x=chunk.onnx,prefix.onnx"):
        with pytest.raises(ValueError):
            cl.parse_build(bad, tmp_path)


def _row(ratio, lo, hi, ms=100.0):
    return {"ratio": ratio, "interval": [lo, hi], "median_ms": ms, "ms_range": [ms - 1, ms + 1], "graph_share": 0.99,
            "graph_ms": {"graphs": ms * 0.99, "prefix": ms * 0.6, "denoise": ms * 0.39}}


def test_the_verdict_is_the_best_builds_ratio_and_interval_at_one_thread():
    latency = {"1": {"fp32": {"ratio": 1.0, "interval": [1, 1]}, "a": _row(0.7, 0.68, 0.72), "b": _row(0.55, 0.5, 0.58)},
               "2": {"b": _row(0.1, 0.1, 0.1)}}
    assert cl.best_build(latency)[0] == "b"
    assert cl.verdict(latency).startswith("met: b at 0.550x [0.500, 0.580]")
    latency["1"]["b"] = _row(0.59, 0.55, 0.63)
    assert cl.verdict(latency).startswith("met by the ratio, not by its whole interval")
    latency["1"]["b"] = _row(0.62, 0.58, 0.66)
    assert cl.verdict(latency).startswith("missed by the ratio; the interval reaches it")
    latency["1"]["b"] = _row(0.65, 0.61, 0.7)
    assert cl.verdict(latency).startswith("missed: b at 0.650x")
    assert cl.verdict({"1": {"fp32": {"ratio": 1.0}}}) == "no qvla build timed"


def test_the_table_has_a_row_per_build_with_memory_error_and_commands():
    result = {"cpu": {"model": "AMD EPYC", "class": "vnni", "flags": ["avx2", "avx512_vnni"]}, "onnxruntime": "1.x",
              "lerobot": "0.4.4", "revision": "abc", "policy": {"type": "smolvla"}, "prefix_tokens": 113,
              "sampling": {"steps": 10}, "action": {"chunk": 50, "padded_dim": 32}, "observation": {"frame": 3, "seed": 1},
              "builds": {"fp32": {"prefix": "g/prefix.onnx", "denoise": "g/denoise.onnx"}, "w4a8": {"prefix": "g/prefix.w4a8.onnx", "denoise": "g/denoise.w4a8.onnx"}},
              "latency": {t: {"fp32": {**_row(1.0, 1.0, 1.0), "vs": None}, "w4a8": _row(0.5, 0.45, 0.55)} for t in "12"},
              "memory": {"fp32": {"runner_mb": 2000.0, "peak_mb": 2500.0, "files_mb": 1500.0},
                         "w4a8": {"runner_mb": 700.0, "peak_mb": 900.0, "files_mb": 400.0}},
              "action_error": {"w4a8": {"mean_abs": 0.01, "max_abs": 0.1, "relative": 0.02}},
              "protocol": {"runs": 3, "rounds": 4, "warmup": 1, "order": "rotate", "run": "a fresh set of sessions",
                           "ratio": "r", "interval": "i"},
              "runs": {"1": [{"load": {"others": 0.5}}]}, "busy_warning": None, "build_commands": ["qvla-export ..."],
              "command": "python -m bench.chunk_latency time ...", "notes": {"pi05": "does not fit"}}
    md = cl.render(result)
    assert "| w4a8 (prefix.w4a8.onnx, denoise.w4a8.onnx) | 100 [99, 101] | 0.500 [0.450, 0.550] |" in md
    assert "| fp32 (prefix.onnx, denoise.onnx) | 100 [99, 101] | 1 |" in md
    assert "| 60 / 39 | 0.990 | 700.0 | 900.0 | 400.0 | 0.0100 / 0.1000 / 0.0200 |" in md
    assert "Target: met: w4a8" in md and "qvla-export ..." in md and "- pi05: does not fit" in md
    assert "Other processes used 0.50-0.50 cores" in md


def test_a_whole_run_on_the_tiny_smolvla(tmp_path):
    pytest.importorskip("lerobot")
    from qvla_compiler.runtime.lerobot_env import lerobot_available

    if lerobot_available():
        pytest.skip(lerobot_available())
    from qvla_compiler.models.export import main as export_main

    tiny = cl._lerobot_tiny()
    policy = tiny.make_policy(tmp_path / "policy", tiny.make_vlm(tmp_path / "vlm"))
    dataset = tiny.make_dataset(tmp_path / "dataset")
    graphs = tmp_path / "graphs"
    assert export_main(["--lerobot", str(policy), "-o", str(graphs)]) == 0
    out = tmp_path / "res"
    assert cl.main(["time", "--export", str(graphs), "--dataset", str(dataset), "--build", "same=prefix.onnx,denoise.onnx",
                    "--threads", "1", "--runs", "1", "--rounds", "2", "--error-frames", "1", "--out", str(out)]) == 0
    result = json.loads(out.with_suffix(".json").read_text())
    assert set(result["latency"]["1"]) == {"fp32", "same"} and result["latency"]["1"]["same"]["ratio"] > 0
    assert result["action_error"]["same"]["max_abs"] == 0.0 and len(result["action_error"]["same"]["frames"]) == 2
    assert result["memory"]["same"]["runner_mb"] > 0 and result["memory"]["fp32"]["peak_mb"] > 0
    row = result["latency"]["1"]["fp32"]
    assert 0 < row["graph_share"] <= 1 and set(row["graph_ms"]) == {"graphs", "prefix", "denoise"}
    assert row["graph_ms"]["prefix"] + row["graph_ms"]["denoise"] <= row["graph_ms"]["graphs"] <= row["median_ms"] * 1.5
    assert "| same (prefix.onnx, denoise.onnx) |" in out.with_suffix(".md").read_text()
