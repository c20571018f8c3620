"""qvla-eval --ray: episodes as Ray tasks give the single-process result (up to wall-clock fields)."""

import json

import pytest

from qvla_compiler.runtime import evaluate, fanout
from test_runtime import stand_in_policy

WALL_CLOCK = ("command", "latency_ms", "reference_latency_ms", "ray")


def test_shards_cover_every_episode_once_in_order():
    shards = fanout.shards_of(("spatial", "goal"), 7, 3)
    assert [(s.suite, s.indices) for s in shards] == [("spatial", (0, 1, 2)), ("spatial", (3, 4, 5)), ("spatial", (6,)),
                                                     ("goal", (0, 1, 2)), ("goal", (3, 4, 5)), ("goal", (6,))]


def test_without_ray_the_option_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)
    model = stand_in_policy(tmp_path / "a.onnx")
    assert evaluate.main([str(model), "--episodes", "1", "--ray", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install" in err


def _without_wall_clock(result: dict) -> dict:
    out = {k: v for k, v in result.items() if k not in WALL_CLOCK}
    out["suites"] = {s: {k: v for k, v in r.items() if k not in ("seconds", "seconds_per_episode")}
                     for s, r in result["suites"].items()}
    return out


def test_a_local_ray_instance_with_two_workers_gives_the_single_process_json(tmp_path):
    ray = pytest.importorskip("ray")
    model, reference = stand_in_policy(tmp_path / "a.onnx", seed=0), stand_in_policy(tmp_path / "b.onnx", seed=1)
    common = [str(model), "--reference", str(reference), "--suite", "all", "--episodes", "6", "--max-steps", "12",
              "--threads", "1", "--no-progress"]
    assert evaluate.main([*common, "--out", str(tmp_path / "one.json")]) == 0
    try:
        ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
        assert evaluate.main([*common, "--ray", "--ray-shard", "4", "--out", str(tmp_path / "ray.json")]) == 0
        assert ray.cluster_resources()["CPU"] == 2
    finally:
        ray.shutdown()
    one, fanned = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "ray"))
    assert fanned["ray"] == {"address": "local", "shard": 4} and one["ray"] is None
    assert one["action_error"]["mean_abs"] > 0 and len(one["episodes"]) == 24
    assert _without_wall_clock(fanned) == _without_wall_clock(one)
    assert fanned["suites"]["goal"]["seconds"] > 0


def test_kept_shards_resume_a_stopped_run_to_the_single_process_json(tmp_path, monkeypatch):
    """--keep-shards: a run stopped after some shards, rerun with the same command, runs only the
    others and writes the uninterrupted run's result; another seed reads none of them back."""
    model, reference = stand_in_policy(tmp_path / "a.onnx", seed=0), stand_in_policy(tmp_path / "b.onnx", seed=1)
    common = [str(model), "--reference", str(reference), "--suite", "spatial", "--episodes", "8", "--max-steps", "12",
              "--threads", "1", "--no-progress", "--ray-shard", "3"]
    assert evaluate.main([*common, "--out", str(tmp_path / "one.json")]) == 0
    real, ran, stop_after = evaluate.run_shard, [], [2]

    def stopping(policy, reference, suite, indices, *a, **kw):
        if len(ran) == stop_after[0]:
            raise KeyboardInterrupt  # the run is stopped while its third shard runs
        ran.append(tuple(indices))
        return real(policy, reference, suite, indices, *a, **kw)

    monkeypatch.setattr(evaluate, "run_shard", stopping)
    kept = ["--keep-shards", str(tmp_path / "shards")]
    with pytest.raises(SystemExit) as stopped:
        evaluate.main([*common, *kept, "--out", str(tmp_path / "kept.json")])
    assert stopped.value.code == 130
    assert not (tmp_path / "kept.json").exists() and ran == [(0, 1, 2), (3, 4, 5)]
    assert sorted(p.name for p in (tmp_path / "shards").iterdir()) == ["spatial.0-2.pkl", "spatial.3-5.pkl"]
    ran.clear()
    stop_after[0] = None
    (tmp_path / "shards" / "spatial.3-5.pkl").write_bytes(b"truncated")  # an unreadable shard is run again
    assert evaluate.main([*common, *kept, "--out", str(tmp_path / "kept.json")]) == 0
    assert ran == [(3, 4, 5), (6, 7)]  # only the shards the stopped run had not (readably) finished
    one, resumed = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "kept"))
    assert _without_wall_clock(resumed) == _without_wall_clock(one)
    ran.clear()
    assert evaluate.main([*common[:-2], "--ray-shard", "3", "--seed", "5", *kept, "--out", str(tmp_path / "s5.json")]) == 0
    assert ran == [(0, 1, 2), (3, 4, 5), (6, 7)]  # another seed: no shard of the first run is read back
