"""Closed loop: Wilson intervals, qvla-eval and qvla-calib on a tiny stand-in ONNX policy."""

import json

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.core.calib_buffer import load_calibration_buffer
from qvla_compiler.core.hashing import file_sha256
from qvla_compiler.runtime import calibrate, evaluate
from qvla_compiler.runtime.envs import STATE_DIM
from qvla_compiler.runtime.policy import OnnxPolicy, chunk_noise
from qvla_compiler.runtime.stats import wilson_interval

H = 8
T = 20


def stand_in_policy(path, seed=0, tokens_len=T):
    """A policy with the qvla I/O signature: actions = tanh(state W + mean(image) + mean(tokens) + noise / 4)."""
    rng = np.random.default_rng(seed)
    batch = "B"
    inputs = [
        helper.make_tensor_value_info("image", TensorProto.FLOAT, [batch, 3, 64, 64]),
        helper.make_tensor_value_info("tokens", TensorProto.INT64, [batch, tokens_len]),
        helper.make_tensor_value_info("state", TensorProto.FLOAT, [batch, STATE_DIM]),
        helper.make_tensor_value_info("noise", TensorProto.FLOAT, [batch, H, 4]),
    ]
    inits = [
        numpy_helper.from_array(rng.normal(0, 0.5, (STATE_DIM, H * 4)).astype(np.float32), "W"),
        numpy_helper.from_array(np.array([-1, H, 4], np.int64), "chunk_shape"),
        numpy_helper.from_array(np.array([-1, 1, 1], np.int64), "one_shape"),
        numpy_helper.from_array(np.array(rng.normal(0, 0.3), np.float32), "c_img"),
        numpy_helper.from_array(np.array(0.01, np.float32), "c_tok"),
        numpy_helper.from_array(np.array(0.25, np.float32), "c_noise"),
    ]
    nodes = [
        helper.make_node("MatMul", ["state", "W"], ["sw"]),
        helper.make_node("Reshape", ["sw", "chunk_shape"], ["s3"]),
        helper.make_node("ReduceMean", ["image"], ["im"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Reshape", ["im", "one_shape"], ["im3"]),
        helper.make_node("Mul", ["im3", "c_img"], ["im_t"]),
        helper.make_node("Cast", ["tokens"], ["tokf"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["tokf"], ["tk"], axes=[1], keepdims=1),
        helper.make_node("Reshape", ["tk", "one_shape"], ["tk3"]),
        helper.make_node("Mul", ["tk3", "c_tok"], ["tk_t"]),
        helper.make_node("Mul", ["noise", "c_noise"], ["nz"]),
        helper.make_node("Add", ["s3", "im_t"], ["a1"]),
        helper.make_node("Add", ["a1", "tk_t"], ["a2"]),
        helper.make_node("Add", ["a2", "nz"], ["a3"]),
        helper.make_node("Tanh", ["a3"], ["actions"]),
    ]
    out = helper.make_tensor_value_info("actions", TensorProto.FLOAT, [batch, H, 4])
    graph = helper.make_graph(nodes, "stand_in_vla", inputs, [out], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("policies")
    return stand_in_policy(d / "a.onnx", seed=0), stand_in_policy(d / "b.onnx", seed=1)


def test_wilson_interval_values():
    assert wilson_interval(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    assert wilson_interval(85, 100) == pytest.approx((0.767164, 0.906940), abs=1e-6)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.277533), abs=1e-6)
    low, high = wilson_interval(20, 20)
    assert high == 1.0 and low == pytest.approx(0.838875, abs=1e-6)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    wide, narrow = wilson_interval(9, 10), wilson_interval(90, 100)
    assert wide[1] - wide[0] > narrow[1] - narrow[0]
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_exact_mcnemar_and_paired_outcomes():
    from qvla_compiler.runtime.stats import mcnemar_exact, paired_outcomes

    # two-sided binomial tails: 2 * P[X <= 2], X ~ Bin(12, 1/2) = 2 * 79 / 4096; 2 * (1/2)^5
    assert mcnemar_exact(10, 2) == pytest.approx(2 * 79 / 4096) and mcnemar_exact(2, 10) == mcnemar_exact(10, 2)
    assert mcnemar_exact(5, 0) == pytest.approx(0.0625)
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(7, 7) == 1.0
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)
    ref = {("spatial", s): s % 2 == 0 for s in range(10)}  # 5 successes
    model = {("spatial", s): s < 5 for s in range(12)}  # seeds 10, 11 not in the reference
    assert paired_outcomes(ref, model) == {"pairs": 10, "reference_only": 2, "model_only": 2, "mcnemar_p": 1.0}


def test_policy_chunk_shape_and_noise_effect(models):
    from qvla_compiler.runtime.envs import make_env

    env = make_env("goal", task=0)
    obs, info = env.reset(seed=0)
    policy = OnnxPolicy(models[0], threads=1)
    a = policy.act_chunk(obs, info["instruction"], chunk_noise(0, 0, H))
    b = policy.act_chunk(obs, info["instruction"], chunk_noise(0, 1, H))
    assert a.shape == (H, 4) and a.dtype == np.float32
    assert not np.allclose(a, b)  # different chunks draw different noise
    assert np.array_equal(chunk_noise(3, 2, H), chunk_noise(3, 2, H))
    env.close()


def _eval(tmp_path, model, *extra):
    out = tmp_path / "result.json"
    rc = evaluate.main([str(model), "--suite", "spatial", "--episodes", "2", "--max-steps", "10",
                        "--threads", "1", "--no-progress", "--out", str(out), *extra])
    assert rc == 0
    return json.loads(out.read_text())


def test_eval_writes_result_json_and_zero_error_against_itself(tmp_path, models):
    model = models[0]
    res = _eval(tmp_path, model, "--reference", str(model), "--seed", "7")
    assert res["command"][0] == "qvla-eval" and str(model) in res["command"]
    assert res["model_sha256"] == file_sha256(model) and len(res["model_sha256"]) == 64
    assert res["reference_sha256"] == res["model_sha256"]
    assert res["seed"] == 7 and res["episodes_per_suite"] == 2
    s = res["suites"]["spatial"]
    assert s["episodes"] == 2 and 0 <= s["successes"] <= 2
    assert s["ci95"] == list(wilson_interval(s["successes"], 2))
    assert [e["seed"] for e in res["episodes"]] == [7, 8] and [e["task"] for e in res["episodes"]] == [0, 1]
    assert all(e["steps"] == 10 for e in res["episodes"])  # the stand-in never succeeds in 10 steps
    assert res["latency_ms"]["mean_chunk"] > 0 and res["latency_ms"]["chunks"] == 2 * 3  # ceil(10 / 4)
    assert s["action_error"]["mean_abs"] == 0.0 and s["action_error"]["count"] == 20
    assert res["action_error"]["max_abs"] == 0.0
    assert s["seconds"] > 0 and s["seconds_per_episode"] == s["seconds"] / 2


def test_step_errors_are_the_executed_actions_distance_to_the_reference(models):
    """evaluate(step_errors=True): every executed step's |a - a_ref| averaged over the action dims,
    in episode order; recomputed here from the chunks both policies returned (4 of 8 executed,
    the last chunk of a 10-step episode executes 2)."""
    from qvla_compiler.runtime.policy import OnnxPolicy

    class Recording(OnnxPolicy):
        def run(self, feeds):
            out = super().run(feeds)
            self.chunks = getattr(self, "chunks", []) + [out[0].astype(np.float64)]
            return out

    policy, reference = Recording(models[0], threads=1), Recording(models[1], threads=1)
    res = evaluate.evaluate(policy, ("spatial",), 2, 0, reference, max_steps=10, progress=False, step_errors=True)
    executed = [4, 4, 2] * 2
    want = np.concatenate([np.abs(a - r)[:n].mean(axis=-1) for a, r, n in zip(policy.chunks, reference.chunks, executed)])
    assert res["step_errors"].shape == (20,) and np.allclose(res["step_errors"], want, rtol=0, atol=1e-12)
    assert res["step_errors"].mean() == pytest.approx(res["action_error"]["mean_abs"], rel=1e-12)
    assert "step_errors" not in evaluate.evaluate(policy, ("spatial",), 1, 0, reference, max_steps=4, progress=False)


def test_eval_reference_error_is_positive_and_runs_are_repeatable(tmp_path, models):
    res = _eval(tmp_path, models[0], "--reference", str(models[1]))
    assert res["action_error"]["mean_abs"] > 1e-3
    again = _eval(tmp_path, models[0])
    assert again["action_error"] is None
    assert again["episodes"] == res["episodes"]  # same seeds + same noise -> same rollouts


def test_eval_paired_comparison_against_another_run(tmp_path, capsys, models):
    other = tmp_path / "float.json"  # another run on the same seeds: it solved seed 0, this one solves none
    other.write_text(json.dumps({"episodes": [{"suite": "spatial", "seed": 0, "success": True},
                                              {"suite": "spatial", "seed": 1, "success": False},
                                              {"suite": "goal", "seed": 0, "success": True}]}))
    res = _eval(tmp_path, models[0], "--paired", str(other))
    assert res["paired"] == {"against": str(other), "pairs": 2, "reference_only": 1, "model_only": 0, "mcnemar_p": 1.0,
                             "suites": {"spatial": {"pairs": 2, "reference_only": 1, "model_only": 0, "mcnemar_p": 1.0}}}
    table = capsys.readouterr().out
    assert "exact McNemar p = 1" in table and table.splitlines()[0].endswith("paired vs float.json: b / c, p")
    assert [line for line in table.splitlines() if line.startswith(("spatial", "all"))] == \
        [line for line in table.splitlines() if line.endswith("1 / 0, p = 1")]  # goal: not in this run
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    for argv in (["--paired", str(bad)], ["--paired", str(other), "--out", str(other)]):
        assert evaluate.main([str(models[0]), "--episodes", "1", "--no-progress", *argv]) == 2
        assert capsys.readouterr().err.count("\n") == 1
    assert json.loads(other.read_text())["episodes"][0]["success"] is True  # the input is never overwritten


def test_eval_bad_input_is_one_line_exit_2(tmp_path, capsys, models):
    out = tmp_path / "r.json"
    assert evaluate.main([str(tmp_path / "missing.onnx"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "model file not found" in err and err.count("\n") == 1
    assert not out.exists()
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not onnx")
    assert evaluate.main([str(garbage)]) == 2
    assert "could not be loaded" in capsys.readouterr().err
    assert evaluate.main([str(models[0]), "--episodes", "0"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    with pytest.raises(SystemExit) as exc:
        evaluate.main([str(models[0]), "--suite", "kitchen"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_calib_buffer_matches_model_signature(tmp_path, models):
    model = models[0]
    out = tmp_path / "buffer.npz"
    rc = calibrate.main([str(model), "-o", str(out), "--samples", "6", "--per-task", "1", "--suite", "object",
                         "--max-steps", "8", "--threads", "1", "--no-progress", "--seed", "3"])
    assert rc == 0
    proto = onnx.load(str(model))
    with np.load(out) as data:
        arrays = {k: data[k] for k in data.files}
    assert set(arrays) == {i.name for i in proto.graph.input}
    for inp in proto.graph.input:
        arr = arrays[inp.name]
        assert arr.dtype == helper.tensor_dtype_to_np_dtype(inp.type.tensor_type.elem_type)
        assert arr.ndim == len(inp.type.tensor_type.shape.dim) and arr.shape[0] == 6
    assert arrays["image"].min() >= 0 and arrays["image"].max() <= 1
    # each sample's noise is one of the chunk noises of the rollouts (4 tasks x seed 3 x 2 chunks)
    candidates = [chunk_noise(3, j, H, stream=1) for j in range(2)]
    assert all(any(np.array_equal(arrays["noise"][i:i + 1], c) for c in candidates) for i in range(6))
    buffer = load_calibration_buffer(out, ir.load(str(model)))  # the compiler accepts it
    assert buffer.num_samples == 6
    assert not list(tmp_path.glob(".*"))  # no temp file left behind


def test_calib_too_few_samples_writes_nothing(tmp_path, capsys, models):
    out = tmp_path / "buffer.npz"
    rc = calibrate.main([str(models[0]), "-o", str(out), "--samples", "100", "--per-task", "1", "--suite", "goal",
                         "--max-steps", "4", "--threads", "1", "--no-progress"])
    assert rc == 2 and not out.exists() and not list(tmp_path.iterdir())
    assert "fewer than --samples" in capsys.readouterr().err


def test_eval_command_line_renders_headless_without_mujoco_gl(tmp_path, models):
    """The installed entry point picks the headless GL backend itself (MUJOCO_GL unset)."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    out = tmp_path / "r.json"
    proc = subprocess.run([sys.executable, "-m", "qvla_compiler.runtime.evaluate", str(models[0]), "--suite", "goal",
                           "--episodes", "1", "--max-steps", "3", "--threads", "1", "--out", str(out)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "goal" in proc.stdout and json.loads(out.read_text())["suites"]["goal"]["episodes"] == 1


@pytest.mark.parametrize("suite", ["spatial", "mt10"])
def test_a_reused_frame_is_a_copy_no_later_observation_shares(suite):
    """With renders skipped a step returns the previous frames, as new arrays: writing into one
    observation changes no other (and gymnasium's checker, on in gym.make, stays quiet)."""
    import warnings

    from qvla_compiler.runtime.envs import make_env

    if suite == "mt10":
        pytest.importorskip("metaworld")
    env = make_env(suite, task=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the passive checker warns on observations sharing an object
        first, _ = env.reset(seed=0)
        env.unwrapped.render_images = False
        second = env.step(np.zeros(4, np.float32))[0]
        third = env.step(np.zeros(4, np.float32))[0]
    assert np.array_equal(first["image"], second["image"]) and np.array_equal(second["wrist"], third["wrist"])
    kept = third["image"].copy()
    second["image"][:] = 0
    first["wrist"][:] = 0
    assert np.array_equal(third["image"], kept) and third["wrist"].any()
    env.close()


@pytest.mark.parametrize("suite", ["spatial", "mt10"])
def test_episodes_skip_the_renders_no_policy_reads_and_stay_the_same(models, suite, monkeypatch):
    """Only a chunk's last step is observed: the other steps' frames are not rendered, and the
    episode (every feed, action, step and the outcome) is the one rendering every step gives."""
    from qvla_compiler.runtime.envs import make_env
    from qvla_compiler.runtime.policy import run_episode

    if suite == "mt10":
        pytest.importorskip("metaworld")
    policy = OnnxPolicy(models[0], threads=1)

    def episode(skip: bool):
        env = make_env(suite, task=0, max_episode_steps=14)
        base = type(env.unwrapped)
        renders = []
        real = base._render
        monkeypatch.setattr(base, "_render", lambda self, *a: renders.append(a) or real(self, *a))
        if not skip:
            monkeypatch.setattr(base, "render_images", property(lambda self: True, lambda self, v: None), raising=False)
        feeds = []
        result = run_episode(env, 3, policy, 4, record=feeds.append)
        monkeypatch.undo()
        env.close()
        return result, feeds, len(renders)

    (a, feeds_a, renders_a), (b, feeds_b, renders_b) = episode(True), episode(False)
    assert (a.success, a.steps, a.chunks) == (b.success, b.steps, b.chunks) and a.steps == 14
    assert all(np.array_equal(x[k], y[k]) for x, y in zip(feeds_a, feeds_b, strict=True) for k in x)
    assert renders_b == 2 * (1 + a.steps) and renders_a == 2 * (1 + a.steps // 4)  # reset + each full chunk's last step


def test_summary_table_shows_a_dash_not_nan_without_a_reference():
    from qvla_compiler.runtime.evaluate import summary_table

    suite = {"successes": 3, "episodes": 4, "ci95": [0.3, 0.95], "action_error": None}
    result = {"suites": {"long": suite, "spatial": {**suite, "action_error": {"mean_abs": 0.0123}}},
              "overall": {"successes": 6, "episodes": 8, "ci95": [0.4, 0.9]}, "average_success_rate": 0.75,
              "action_error": None, "latency_ms": {"mean_chunk": float("nan"), "chunks": 0}}
    table = summary_table(result)
    assert "nan" not in table and table.splitlines()[1].rstrip().endswith("-") and "0.0123" in table
    assert "paired" not in table  # nothing to pair with: no column


def test_summary_table_pairs_each_suite_and_says_what_the_in_loop_time_is():
    """Successes with their Wilson interval, b / c and the exact McNemar p per suite and over all, and the
    in-loop chunk time under the table, named for what it is (not the latency)."""
    from qvla_compiler.runtime.evaluate import summary_table

    suite = {"successes": 17, "episodes": 20, "ci95": list(wilson_interval(17, 20)), "action_error": {"mean_abs": 0.011}}
    paired = {"against": "build/eval.float.json", "pairs": 40, "reference_only": 3, "model_only": 1, "mcnemar_p": 0.625,
              "suites": {"goal": {"pairs": 20, "reference_only": 3, "model_only": 0, "mcnemar_p": 0.25},
                         "long": {"pairs": 20, "reference_only": 0, "model_only": 1, "mcnemar_p": 1.0}}}
    result = {"suites": {"goal": suite, "long": suite}, "overall": {"successes": 34, "episodes": 40, "ci95": [0.71, 0.93]},
              "average_success_rate": 0.85, "action_error": {"mean_abs": 0.011}, "paired": paired,
              "latency_ms": {"mean_chunk": 12.345, "chunks": 240}}
    lines = summary_table(result).splitlines()
    assert lines[0].split() == ["suite", "success", "95%", "Wilson", "CI", "mean", "|a-a_ref|", "paired", "vs",
                                "eval.float.json:", "b", "/", "c,", "p"]
    rows = {line.split()[0]: line for line in lines[1:4]}
    assert rows["goal"].split()[1:4] == ["17/20", "[0.640,", "0.948]"] and rows["goal"].endswith("3 / 0, p = 0.25")
    assert rows["long"].endswith("0 / 1, p = 1") and rows["all"].endswith("3 / 1, p = 0.625")
    in_loop = [line for line in lines if line.startswith("in-loop")]
    assert len(in_loop) == 1 and "12.35 ms (mean of 240 calls)" in in_loop[0] and "not the latency" in in_loop[0]
    assert "nan" not in "\n".join(lines)


def test_paired_by_suite_and_its_cell():
    from qvla_compiler.runtime.stats import paired_by_suite, paired_cell

    ref = {("goal", s): s < 8 for s in range(10)} | {("long", s): False for s in range(10)}
    model = {("goal", s): s < 5 for s in range(10)} | {("long", s): s == 0 for s in range(10)} | {("object", 0): True}
    by = paired_by_suite(ref, model)
    assert list(by) == ["goal", "long", "object"]
    assert by["goal"] == {"pairs": 10, "reference_only": 3, "model_only": 0, "mcnemar_p": 0.25}  # 2 * (1/2)^3
    assert by["long"]["mcnemar_p"] == 1.0 and by["object"]["pairs"] == 0
    assert paired_cell(by["goal"]) == "3 / 0, p = 0.25" and paired_cell(by["object"]) == "-" and paired_cell(None) == "-"
    assert paired_cell({"pairs": 100, "reference_only": 42, "model_only": 18, "mcnemar_p": 0.0026711}) == "42 / 18, p = 0.00267"


def test_busy_warning_counts_the_cores_other_processes_took():
    """Other processes' cores = (the machine's busy CPU time - this process's) / wall time; busy when they
    and the measuring threads need more than the machine's cores (BUSY_MARGIN of slack)."""
    from qvla_compiler.runtime import latency

    before, after = {"wall": 10.0, "own": 1.0, "busy": 100.0}, {"wall": 12.0, "own": 4.0, "busy": 104.5}
    load = latency.other_load(before, after, threads=2)
    assert load["others"] == pytest.approx(0.75) and load["cpus"] >= 1  # (4.5 - 3) / 2
    idle = {"others": 0.1, "load1": 2.9, "cpus": 2}  # a high load average left by the loop before: not busy
    assert latency.busy_warning({1: idle, 2: idle}) is None
    assert latency.busy_warning({1: {"others": 1.2, "load1": 2.0, "cpus": 2}}) is None  # 1 + 1.2 <= 2 + 0.25
    line = latency.busy_warning({1: {"others": 1.2, "load1": 2.0, "cpus": 2}, 2: {"others": 0.75, "load1": 3.1, "cpus": 2}})
    assert line.startswith("warning: the machine was busy") and "\n" not in line
    assert "0.8 of its 2 cores beside the 2 measuring thread(s), load average 3.10" in line
    snap = latency.load_snapshot()  # the real counters: this process's CPU time never exceeds the machine's
    assert snap["busy"] is None or snap["busy"] >= snap["own"] > 0


def test_busy_without_proc_stat_reads_the_load_average(monkeypatch):
    from qvla_compiler.runtime import latency

    monkeypatch.setattr(latency.os, "getloadavg", lambda: (3.5, 2.0, 1.0))
    none = {"wall": 0.0, "own": 0.0, "busy": None}
    assert latency.other_load(none, {**none, "wall": 1.0}, threads=2) == {"others": 1.5, "load1": 3.5,
                                                                           "cpus": latency.os.cpu_count()}
