"""qvla-reproduce: stage plan, skip/resume logic, failure handling and the report (no training)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import pytest
import torch

from qvla_compiler.models import reproduce

SUITES = reproduce.SUITES


def namespace(tmp_path) -> argparse.Namespace:
    return argparse.Namespace(data=str(tmp_path / "data"), run=str(tmp_path / "run"), steps1=5000, steps1b=4500, steps2=1200,
                              episodes=100)


def done_run(tmp_path, successes=(90, 80, 85, 70), episodes=100):
    """A data/run layout in which every stage's output exists."""
    data, run = tmp_path / "data", tmp_path / "run"
    for s in SUITES:
        for folder, name in ((data / "demos", s), (data / "dagger1", f"{s}_dagger1")):
            folder.mkdir(parents=True, exist_ok=True)
            (folder / f"{name}.npz").write_bytes(b"")
    for stage, steps, hours in (("stage1", 5000, 2.5), ("stage1b", 4500, 2.2), ("stage2", 1200, 0.6)):
        (run / stage).mkdir(parents=True)
        torch.save({"step": steps, "elapsed": hours * 3600}, run / stage / "last.pt")
    (run / "stage2" / "policy.pt").write_bytes(b"")
    old = time.time() - 100
    os.utime(run / "stage2" / "policy.pt", (old, old))
    (run / "fp32.onnx").write_bytes(b"")
    os.utime(run / "fp32.onnx", (old + 50, old + 50))  # newer than the fine-tune, older than the results
    (run / "eval").mkdir()
    for s, k in zip(SUITES, successes):
        result = {"successes": k, "episodes": episodes, "seconds_per_episode": 0.5}
        (run / "eval" / f"{s}.json").write_text(json.dumps({"suites": {s: result}}))
    return ["--data", str(data), "--run", str(run)]


def test_plan_lists_every_stage_in_order_and_runs_nothing(tmp_path, capsys):
    args = ["--data", str(tmp_path / "data"), "--run", str(tmp_path / "run")]
    assert reproduce.main(args + ["--plan"]) == 0
    lines = capsys.readouterr().out.splitlines()
    stages = [line.split(":")[0].lstrip("[") for line in lines]
    assert list(dict.fromkeys(stages)) == ["demos", "train", "restart", "dagger", "finetune", "bundle", "eval"]
    assert all("to do" in line for line in lines)
    assert not (tmp_path / "run").exists()
    text = "\n".join(lines)
    # the fine-tune starts from stage 1's EMA and trains on both demonstration folders
    # the restart continues stage 1; DAgger and the fine-tune start from the restart's EMA
    assert f"--run {tmp_path}/run/stage1b --init {tmp_path}/run/stage1/policy.pt" in text
    assert f"--init {tmp_path}/run/stage1b/policy.pt" in text
    assert f"--data {tmp_path}/data/demos {tmp_path}/data/dagger1" in text
    assert f"--policy {tmp_path}/run/stage1b/policy.pt" in text


def test_train_stage_is_done_only_at_its_step_budget(tmp_path):
    ns = namespace(tmp_path)
    (tmp_path / "run" / "stage1").mkdir(parents=True)
    assert not reproduce.stage_done("train", ns)
    torch.save({"step": 4800}, tmp_path / "run" / "stage1" / "last.pt")
    assert not reproduce.stage_done("train", ns)
    torch.save({"step": 5000}, tmp_path / "run" / "stage1" / "last.pt")
    assert reproduce.stage_done("train", ns)


def test_finished_run_writes_the_report_without_running_a_stage(tmp_path, capsys, monkeypatch):
    args = done_run(tmp_path)
    monkeypatch.setattr(reproduce, "run_stage", lambda *a: (_ for _ in ()).throw(AssertionError("ran a stage")))
    assert reproduce.main(args) == 0
    report = (tmp_path / "run" / "REPRODUCE.md").read_text()
    assert "| spatial | 90/100 | [82.6, 94.5] | 0.50 s |" in report
    assert "| average | 81.2% |" in report
    assert "stage 1 2.50 h, restart 2.20 h, fine-tune 0.60 h" in report
    assert "python -m qvla_compiler.models.train" in report
    # no driver ran a stage here: no time is made up for them
    assert report.count("not timed") == 7 and " min |" not in report


def test_stale_export_is_redone(tmp_path):
    done_run(tmp_path)
    assert reproduce.stage_done("bundle", namespace(tmp_path))
    new = time.time() + 10  # a fine-tune checkpoint newer than the export
    os.utime(tmp_path / "run" / "stage2" / "policy.pt", (new, new))
    assert not reproduce.stage_done("bundle", namespace(tmp_path))


def test_failing_stage_exits_1_with_one_line_and_no_report(tmp_path, capsys, monkeypatch):
    args = done_run(tmp_path)
    (tmp_path / "run" / "eval" / "goal.json").unlink()
    fail = [[sys.executable, "-c", "raise SystemExit(3)"]]
    real = reproduce.stage_commands
    monkeypatch.setattr(reproduce, "stage_commands", lambda a: {**real(a), "eval": fail})
    assert reproduce.main(args) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "stage eval failed (exit 3)" in err
    assert not (tmp_path / "run" / "REPRODUCE.md").exists()
    # the failed attempt's wall time is logged, as an interrupted one's is
    assert set(json.loads((tmp_path / "run" / "reproduce.json").read_text())) == {"eval"}


def test_bad_step_count_is_rejected(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        reproduce.main(["--run", str(tmp_path / "run"), "--steps1", "0"])
    assert e.value.code == 2
    assert "--steps1" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_results_of_an_older_export_or_another_episode_count_are_redone(tmp_path):
    done_run(tmp_path)
    ns = namespace(tmp_path)
    assert reproduce.stage_done("eval", ns)
    new = time.time() + 10  # re-exported after the goal suite was evaluated
    os.utime(tmp_path / "run" / "fp32.onnx", (new, new))
    for s in ("spatial", "object", "long"):
        os.utime(tmp_path / "run" / "eval" / f"{s}.json", (new + 1, new + 1))
    assert reproduce.suites_to_do("eval", ns) == ["goal"]
    evals = reproduce.stage_commands(ns)["eval"]
    assert len(evals) == 1 and evals[0][evals[0].index("--suite") + 1] == "goal"
    ns.episodes = 50
    assert reproduce.suites_to_do("eval", ns) == list(reproduce.EVAL_ORDER)


def test_dagger_data_of_an_older_restart_policy_is_redone(tmp_path):
    done_run(tmp_path)
    ns = namespace(tmp_path)
    policy = tmp_path / "run" / "stage1b" / "policy.pt"
    policy.write_bytes(b"")
    old = time.time() - 1000
    os.utime(policy, (old, old))
    assert reproduce.stage_done("dagger", ns)
    new = time.time() + 10
    os.utime(policy, (new, new))
    os.utime(tmp_path / "data" / "dagger1" / "long_dagger1.npz", (new + 1, new + 1))
    assert reproduce.suites_to_do("dagger", ns) == ["spatial", "object", "goal"]
    cmd = reproduce.stage_commands(ns)["dagger"][0]
    assert cmd[cmd.index("--suites") + 1:] == ["spatial", "object", "goal"]


def test_second_driver_on_the_same_run_is_refused(tmp_path, capsys):
    import fcntl

    args = done_run(tmp_path)
    with open(tmp_path / "run" / ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert reproduce.main(args) == 1
    assert "another qvla-reproduce is running" in capsys.readouterr().err


def test_lanes_kill_running_children_when_interrupted(tmp_path, monkeypatch):
    """An exception while a stage runs (SIGTERM becomes SystemExit) kills the stage's children."""
    started = []
    real_popen = reproduce.subprocess.Popen

    def popen(*a, **kw):
        started.append(real_popen(*a, **kw))
        return started[-1]

    def interrupted(seconds):
        if len(started) == 2 and (tmp_path / "grandchild").exists():
            raise SystemExit(143)
        real_sleep(seconds)

    real_sleep = reproduce.time.sleep

    monkeypatch.setattr(reproduce.subprocess, "Popen", popen)
    monkeypatch.setattr(reproduce.time, "sleep", interrupted)
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    # a stage whose own workers outlive a plain kill of it (demos' multiprocessing Pool)
    forker = [sys.executable, "-c", f"import subprocess, sys, time; p = subprocess.Popen({sleeper!r}); "
              f"open({str(tmp_path / 'grandchild')!r}, 'w').write(str(p.pid)); time.sleep(60)"]
    with pytest.raises(SystemExit):
        reproduce.run_in_lanes([[sleeper], [forker]], [tmp_path / "a.log", tmp_path / "b.log"])
    assert len(started) == 2 and all(p.poll() is not None for p in started)
    grandchild = Path(f"/proc/{(tmp_path / 'grandchild').read_text()}/stat")
    for _ in range(50):  # killed: gone, or a zombie until init reaps it
        if not grandchild.exists() or grandchild.read_text().split(")")[1].split()[0] == "Z":
            break
        real_sleep(0.1)
    else:
        raise AssertionError("the stage's own child outlived the interrupted stage")


def test_suites_left_are_decided_when_the_stage_starts(tmp_path, monkeypatch):
    """One DAgger file older than the restart's policy when the driver starts, then the restart finishes and
    writes a newer policy: the DAgger stage must redo every suite, not the one listed at the start."""
    args = done_run(tmp_path)
    data, run = tmp_path / "data", tmp_path / "run"
    (run / "eval" / "goal.json").unlink()
    torch.save({"step": 4000, "elapsed": 1.0}, run / "stage1b" / "last.pt")  # the restart is not done yet
    old = time.time() - 500
    (run / "stage1b" / "policy.pt").write_bytes(b"")
    os.utime(run / "stage1b" / "policy.pt", (old, old))
    older = old - 100  # at the start only this suite's DAgger file is older than the policy
    os.utime(data / "dagger1" / "long_dagger1.npz", (older, older))
    assert reproduce.suites_to_do("dagger", namespace(tmp_path)) == ["long"]
    ran = {}

    def fake_stage(name, cmds, run_dir):
        ran[name] = cmds
        if name == "restart":  # the restart finishes: a newer policy, the step budget reached
            torch.save({"step": 4500, "elapsed": 2.0}, run / "stage1b" / "last.pt")
            new = time.time() + 50
            os.utime(run / "stage1b" / "policy.pt", (new, new))
        if name == "dagger":
            cmd = cmds[0]
            assert cmd[cmd.index("--suites") + 1:] == list(SUITES)
            for s in SUITES:
                later = time.time() + 100
                os.utime(data / "dagger1" / f"{s}_dagger1.npz", (later, later))
        if name == "eval":
            (run / "eval" / "goal.json").write_text(
                json.dumps({"suites": {"goal": {"successes": 85, "episodes": 100}}}))

    monkeypatch.setattr(reproduce, "run_stage", fake_stage)
    assert reproduce.main(args) == 0
    assert list(ran) == ["restart", "dagger", "eval"]


def test_the_mt10_plan_runs_the_same_recipe_on_metaworld(tmp_path, capsys):
    args = ["--suite", "mt10", "--data", str(tmp_path / "data"), "--run", str(tmp_path / "run")]
    assert reproduce.main(args + ["--plan"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert list(dict.fromkeys(line.split(":")[0].lstrip("[") for line in lines)) == [
        "demos", "train", "restart", "dagger", "finetune", "bundle", "eval"]
    text = "\n".join(lines)
    assert f"models.demos -o {tmp_path}/data/demos --episodes-per-task 100 --suites mt10" in text
    assert "--tag _dagger1 --suites mt10" in text
    wrist = {line.split(":")[0].lstrip("[") for line in lines if line.endswith(" --wrist")}
    assert wrist == {"restart", "finetune"}  # the gripper camera joins from the restart on
    evals = [line for line in lines if line.startswith("[eval")]
    assert len(evals) == 1 and "--suite mt10 --episodes 500 --seed 0 --threads 2" in evals[0]
    assert reproduce.main(args + ["--plan", "--ray"]) == 0
    assert "--suite mt10 --episodes 500 --seed 0 --ray local" in capsys.readouterr().out
    assert f"--keep-shards {tmp_path}/run/eval/shards/mt10" in evals[0]  # a stopped evaluation resumes
    # the spelling, `qvla-reproduce --suite metaworld`, is the same plan
    assert reproduce.main(["--suite", "metaworld", *args[2:], "--plan"]) == 0
    assert capsys.readouterr().out.splitlines() == lines
