"""qvla-reproduce: the bundled policy from scripted demonstrations, as one resumable command.

The recipe is behaviour cloning followed by one DAgger round (Ross et al., 2011), whose labels
also come from the scripted expert:

1. ``demos``:    2400 expert demonstrations with noise and recovery bursts (models/demos.py);
2. ``train``:    ``qvla-train`` from scratch on them (``--steps1``, cosine schedule);
3. ``restart``:  a second cosine cycle on the same data from stage 1's EMA (``--steps1b``; a warm
                 restart as in SGDR, Loshchilov & Hutter 2017). The bundled lineage trained ~9700
                 behaviour-cloning steps in several such cycles; one 5000-step cycle followed by
                 the DAgger fine-tune reached only 27.5% (docs/bundled-policy.md);
4. ``dagger``:   480 episodes in which the restart's policy drives for a random number of steps and
                 the expert then takes over; only the expert's recovery is trained on, i.e. the
                 states the policy itself reaches are labelled by the expert;
5. ``finetune``: ``qvla-train --init`` on the union (``--steps2``, re-warmed lower learning rate);
6. ``bundle``:   the fine-tune's EMA weights in float16 (models/bundle.py) -> ``RUN/vla.pt``;
7. ``eval``:     its ONNX export, 100 episodes per suite on seeds 0-99 (training uses >= 1e6),
                 two suites at a time on the two cores; the table goes to ``RUN/REPRODUCE.md``.

``--suite mt10`` runs the same recipe on Meta-World's MT10 (the metaworld extra): demonstrations
from Meta-World's experts on sampled variations, a policy with its own vocabulary, the gripper
camera added from the restart on (``--wrist``; its warm start copies the front view's position
embedding for the new view, models/train.py ``with_added_view``), and the evaluation on the
benchmark's 500 (task, variation) pairs, 50 per task (``--ray``: as Ray tasks).

Every stage is skipped when its outputs are current and the training stages resume from their
``last.pt``, so after an interruption the same command carries on. A finished training stage is
not redone because an earlier stage changed (it cannot resume into new data): delete its folder. Each stage's command is
printed before it runs (``--plan`` prints them all and runs nothing).

    nohup qvla-reproduce > runs/repro.out 2>&1 &
    nohup qvla-reproduce --suite mt10 > runs/repro-mt10.out 2>&1 &    # data/mt10, runs/repro-mt10
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from qvla_compiler.core.atomic import write_json_atomic, write_text_atomic
from qvla_compiler.runtime.envs import SUITES
from qvla_compiler.runtime.stats import wilson_interval

# eval runs two processes on one core each, process k taking EVAL_ORDER[k::2]: (long, goal) and
# (spatial, object), which balances them (long's episodes are the slowest)
EVAL_ORDER = ("long", "spatial", "goal", "object")
# The benchmarks: qvla-reproduce --suite and bench/run.py --benchmark (which reads this registry).
# Each with its suites (in evaluation order) and episodes per suite; qvla-reproduce's data and run
# folders, demonstrations per task and the arguments of the training stages after the first; and
# under "bench" bench/run.py's results and build folders (relative to the repository) and the
# stages it leaves out (scale measures the compiler, not a benchmark: the tabletop run has it).
BENCHMARKS = {
    "tabletop": {"suites": EVAL_ORDER, "data": "data", "run": "runs/repro", "episodes": 100, "per_task": 150,
                 "later_args": (), "bench": {"out": "bench/results", "build": "build/bench", "skip": ()}},
    # 50 episodes per task = the 500 (task, variation) pairs; 100 demonstrations per task (~4 GB in memory).
    # From the restart on the policy also sees the gripper camera: the corner camera shows a reach or
    # pick-place goal as one pixel, with its depth unresolved, while the gripper view shows it large
    # as the hand closes in (stage 1 at 2000 steps: reach, push, pick-place 0/3 each, the other
    # seven tasks 19/21; at 5000 steps 22/30, push and pick-place still 0/3)
    "mt10": {"suites": ("mt10",), "data": "data/mt10", "run": "runs/repro-mt10", "episodes": 500, "per_task": 100,
             "later_args": ("--wrist",),
             "bench": {"out": "bench/results/mt10", "build": "build/bench-mt10", "skip": ("scale",)}},
}


def suites_of(args) -> tuple[str, ...]:
    """The run's suites in the order their data is listed (SUITES' order for the tabletop)."""
    return SUITES if getattr(args, "suite", "tabletop") == "tabletop" else BENCHMARKS[args.suite]["suites"]


def eval_order(args) -> tuple[str, ...]:
    return BENCHMARKS[getattr(args, "suite", "tabletop")]["suites"]


PY = [sys.executable, "-m"]
# each training stage: its run folder under RUN and the argument holding its step budget
TRAINING = {"train": ("stage1", "steps1"), "restart": ("stage1b", "steps1b"), "finetune": ("stage2", "steps2")}


class Layout:
    """Where each stage's files live: DATA/{demos,dagger1}/, RUN/{stage1,stage1b,stage2,eval}/, RUN/vla.pt."""

    def __init__(self, args):
        self.data, self.run = Path(args.data), Path(args.run)
        self.demos_dir, self.dagger_dir = self.data / "demos", self.data / "dagger1"
        self.stage1, self.stage1b, self.stage2 = (self.run / TRAINING[k][0] for k in ("train", "restart", "finetune"))
        self.bundle, self.onnx = self.run / "vla.pt", self.run / "fp32.onnx"

    def demos(self, suite: str) -> Path:
        return self.demos_dir / f"{suite}.npz"

    def dagger(self, suite: str) -> Path:
        return self.dagger_dir / f"{suite}_dagger1.npz"

    def eval(self, suite: str) -> Path:
        return self.run / "eval" / f"{suite}.json"


def _newer(path: Path, source: Path) -> bool:
    """``path`` exists and was written after ``source`` (a missing source counts as older)."""
    return path.exists() and (not source.exists() or path.stat().st_mtime > source.stat().st_mtime)


def _eval_current(lay: Layout, suite: str, episodes: int) -> bool:
    """A suite's result is current if it is newer than the export and has the asked episodes."""
    if not _newer(lay.eval(suite), lay.onnx):
        return False
    result = json.loads(lay.eval(suite).read_text())["suites"][suite]
    return result["episodes"] == episodes


def suites_to_do(name: str, args) -> list[str]:
    """The suites a per-suite stage still has to (re)make; [] when it is done."""
    lay = Layout(args)
    if name == "demos":
        return [s for s in suites_of(args) if not lay.demos(s).exists()]
    if name == "dagger":  # DAgger data belongs to the policy that drove it
        return [s for s in suites_of(args) if not _newer(lay.dagger(s), lay.stage1b / "policy.pt")]
    if name == "eval":
        return [s for s in eval_order(args) if not _eval_current(lay, s, args.episodes)]
    raise ValueError(name)


def stage_commands(args) -> dict[str, list[list[str]]]:
    """Each stage's commands, in order; per-suite stages list only the suites left to do."""
    lay = Layout(args)
    demos, dagger = str(lay.demos_dir), str(lay.dagger_dir)

    def suites(name: str, order=None) -> list[str]:
        return suites_to_do(name, args) or list(order or suites_of(args))

    # one suite (MT10) takes both cores itself: two ORT threads, or a Ray task per shard
    spread = (["--ray", args.ray] if getattr(args, "ray", None) else ["--threads", "2"]) if len(eval_order(args)) == 1 \
        else ["--threads", "1"]
    evals = [PY + ["qvla_compiler.runtime.evaluate", str(lay.onnx), "--suite", s, "--episodes", str(args.episodes),
                   "--seed", "0", *spread, "--no-progress", "--out", str(lay.eval(s)),
                   # a stopped evaluation (500 MT10 episodes: most of an hour) keeps its finished shards
                   "--keep-shards", str(lay.run / "eval" / "shards" / s)]
             for s in suites("eval", eval_order(args))]
    per_task = getattr(args, "episodes_per_task", None) or BENCHMARKS[getattr(args, "suite", "tabletop")]["per_task"]
    later = list(BENCHMARKS[getattr(args, "suite", "tabletop")]["later_args"])  # the restart's and fine-tune's own
    return {
        "demos": [PY + ["qvla_compiler.models.demos", "-o", demos, "--episodes-per-task", str(per_task),
                        "--suites", *suites("demos")]],
        "train": [PY + ["qvla_compiler.models.train", "--data", demos, "--run", str(lay.stage1),
                        "--steps", str(args.steps1)]],
        "restart": [PY + ["qvla_compiler.models.train", "--data", demos, "--run", str(lay.stage1b),
                          "--init", str(lay.stage1 / "policy.pt"), "--steps", str(args.steps1b), *later]],
        "dagger": [PY + ["qvla_compiler.models.demos", "-o", dagger, "--episodes-per-task", "30",
                         "--policy", str(lay.stage1b / "policy.pt"), "--seed-offset", "5000", "--tag", "_dagger1",
                         "--suites", *suites("dagger")]],
        "finetune": [PY + ["qvla_compiler.models.train", "--data", demos, dagger, "--run", str(lay.stage2),
                           "--init", str(lay.stage1b / "policy.pt"), "--lr", "1.5e-4", "--warmup", "100",
                           "--steps", str(args.steps2), *later]],
        "bundle": [PY + ["qvla_compiler.models.bundle", str(lay.stage2 / "policy.pt"), str(lay.bundle)],
                   PY + ["qvla_compiler.models.export", "--checkpoint", str(lay.bundle), "-o", str(lay.onnx)]],
        "eval": evals,
    }


def _last_checkpoint_field(run: Path, key: str, default):
    """One field of a training stage's last.pt (`default` before its first save)."""
    last = run / "last.pt"
    if not last.exists():
        return default
    import torch  # optional: torch (the sim extra), only here: the driver's other work needs none

    # mmap: only the field is read, not the 100 MB of weights and optimizer state
    return torch.load(last, map_location="cpu", weights_only=False, mmap=True).get(key, default)


def trained_steps(run: Path) -> int:
    """The step a training stage's last.pt reached (0 before its first save)."""
    return int(_last_checkpoint_field(run, "step", 0))


def _train_done(run: Path, steps: int) -> bool:
    """A training stage is done when its last.pt reached the stage's step budget (train.py writes
    policy.pt before last.pt, so that policy is the final one)."""
    return trained_steps(run) >= steps


def stage_done(name: str, args) -> bool:
    lay = Layout(args)
    if name in ("demos", "dagger", "eval"):
        return not suites_to_do(name, args)
    if name in TRAINING:
        folder, budget = TRAINING[name]
        return _train_done(lay.run / folder, getattr(args, budget))
    if name == "bundle":  # the export is checked against PyTorch by qvla-export, or not written
        return _newer(lay.onnx, lay.stage2 / "policy.pt")
    raise ValueError(name)


def shell_line(cmd: list[str]) -> str:
    return " ".join(cmd).replace(f"{sys.executable} -m ", "python -m ")


def run_in_lanes(lanes: list[list[list[str]]], logs: list[Path]) -> int:
    """Run each lane's commands one after the other, the lanes side by side; the first failure's
    exit code (0 if none). On any exception (SIGTERM included) the running children are killed."""
    files = [open(log, "ab") for log in logs]
    queues = [list(lane) for lane in lanes]
    running: dict[int, subprocess.Popen] = {}
    code = 0
    try:
        while code == 0 and (running or any(queues)):
            for i, q in enumerate(queues):
                if i not in running and q:
                    # a session of its own: the stage's worker processes (demos' Pool) die with it below
                    running[i] = subprocess.Popen(q.pop(0), stdout=files[i], stderr=subprocess.STDOUT,
                                                  start_new_session=True)
            for i, proc in list(running.items()):
                if proc.poll() is not None:
                    code = code or proc.returncode
                    del running[i]
            time.sleep(0.2)
    finally:
        for proc in running.values():
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # the child and every process it started
            except ProcessLookupError:
                pass
            proc.wait()
        for f in files:
            f.close()
    return code


def run_stage(name: str, commands: list[list[str]], run: Path) -> None:
    """Run one stage; eval's suites go to two processes on one core each."""
    if name == "eval":
        (run / "eval").mkdir(parents=True, exist_ok=True)
        code = run_in_lanes([commands[0::2], commands[1::2]], [run / "eval.0.log", run / "eval.1.log"])
    else:
        code = run_in_lanes([commands], [run / f"{name}.log"])
    if code:
        raise RuntimeError(f"stage {name} failed (exit {code}); see {run}/{name}*.log")


def write_report(args, commands: dict[str, list[list[str]]], times: dict[str, float]) -> Path:
    """RUN/REPRODUCE.md: the success table, each stage's command and wall time."""
    run = Path(args.run)
    rows, total = [], 0.0
    for s in suites_of(args):
        r = json.loads((run / "eval" / f"{s}.json").read_text())["suites"][s]
        lo, hi = wilson_interval(r["successes"], r["episodes"])
        rate = 100.0 * r["successes"] / r["episodes"]
        total += rate
        per_episode = f"{r['seconds_per_episode']:.2f} s" if "seconds_per_episode" in r else "not recorded"
        rows.append(f"| {s} | {r['successes']}/{r['episodes']} | [{100 * lo:.1f}, {100 * hi:.1f}] | {per_episode} |")
    hours = {k: _last_checkpoint_field(run / k, "elapsed", 0.0) / 3600 for k, _ in TRAINING.values()}
    lines = ["# qvla-reproduce", "", "| suite | success | 95% Wilson interval | wall time per episode |", "|---|---|---|---|",
             *rows, f"| average | {total / len(suites_of(args)):.1f}% | | |", "",
             f"Training wall time over all resumes: stage 1 {hours['stage1']:.2f} h, restart {hours['stage1b']:.2f} h, "
             f"fine-tune {hours['stage2']:.2f} h.",
             "", "| stage | wall time logged by the driver | command |", "|---|---|---|"]
    for name, cmds in commands.items():
        shown = " && ".join(shell_line(c) for c in cmds)
        took = f"{times[name] / 60:.1f} min" if name in times else "not timed (its outputs predate the driver's log)"
        lines.append(f"| {name} | {took} | `{shown}` |")
    out = run / "REPRODUCE.md"
    write_text_atomic(out, "\n".join(lines) + "\n")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="qvla-reproduce", description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", choices=(*BENCHMARKS, "metaworld"), default="tabletop",
                   help="the benchmark: the four tabletop suites (the bundled policy) or Meta-World's MT10 "
                        "(mt10, or its alias metaworld)")
    p.add_argument("--data", default=None, help="demonstrations go to DATA/demos and DATA/dagger1 "
                                                "(default data, or data/mt10 with --suite mt10)")
    p.add_argument("--run", default=None, help="training runs, the bundled weights, the evaluation "
                                               "(default runs/repro, or runs/repro-mt10)")
    p.add_argument("--episodes-per-task", type=int, default=None,
                   help="expert demonstrations per task (default 150, MT10 100)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="MT10's evaluation as Ray tasks (qvla-eval --ray; default: one process on two threads)")
    p.add_argument("--steps1", type=int, default=5000, help="from-scratch training steps")
    p.add_argument("--steps1b", type=int, default=4500, help="steps of the second cosine cycle (warm restart)")
    p.add_argument("--steps2", type=int, default=1200, help="fine-tuning steps after the DAgger round")
    p.add_argument("--episodes", type=int, default=None, help="evaluation episodes per suite (default 100, MT10 500)")
    p.add_argument("--plan", action="store_true", help="print every stage's command and whether it is done")
    args = p.parse_args(argv)
    args.suite = "mt10" if args.suite == "metaworld" else args.suite
    defaults = BENCHMARKS[args.suite]
    args.data, args.run = args.data or defaults["data"], args.run or defaults["run"]
    args.episodes = args.episodes if args.episodes is not None else defaults["episodes"]
    args.episodes_per_task = args.episodes_per_task or defaults["per_task"]
    if min(args.steps1, args.steps1b, args.steps2, args.episodes, args.episodes_per_task) < 1:
        p.error("--steps1, --steps1b, --steps2, --episodes and --episodes-per-task must be >= 1")
    commands = stage_commands(args)
    run = Path(args.run)
    if args.plan:
        for name, cmds in commands.items():
            if name in TRAINING:
                folder, budget_arg = TRAINING[name]
                step, budget = trained_steps(run / folder), getattr(args, budget_arg)
                state = "done" if step >= budget else f"to do, step {step}/{budget}"
            else:
                state = "done" if stage_done(name, args) else "to do"
            for c in cmds:
                print(f"[{name}: {state}] {shell_line(c)}")
        return 0
    run.mkdir(parents=True, exist_ok=True)
    lock = open(run / ".lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"qvla-reproduce: another qvla-reproduce is running on {run}", file=sys.stderr)
        return 1
    # SIGTERM (kill, a session's end) unwinds like Ctrl-C, so the running stage's children die too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    times_path = run / "reproduce.json"
    times = json.loads(times_path.read_text()) if times_path.exists() else {}
    for name in commands:
        if stage_done(name, args):
            print(f"{name}: done", flush=True)
            continue
        cmds = stage_commands(args)[name]  # now: which suites are left depends on the stages before
        for c in cmds:
            print(f"{time.strftime('%H:%M:%S')} {name}: {shell_line(c)}", flush=True)
        t0 = time.time()
        try:
            run_stage(name, cmds, run)
        except RuntimeError as e:
            print(f"qvla-reproduce: {e}", file=sys.stderr)
            return 1
        finally:  # an interrupted attempt's time counts too: the stage resumes where it stopped
            times[name] = times.get(name, 0.0) + time.time() - t0
            write_json_atomic(times_path, times)
    print(f"wrote {write_report(args, stage_commands(args), times)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
