"""The qvla benchmark: every configuration on the same seeds and the same calibration buffer.

    python -m bench.run [--episodes 100] [--suites all] [--configs a,b,...] [--checkpoint PATH]
                        [--out bench/results] [--build build/bench] [--resume] [--stages ...]
                        [--jobs 2 | --ray [ADDRESS]] [--benchmark {tabletop,mt10}]

from the repository root.

`--benchmark mt10` runs the same stages on Meta-World's MT10 (the metaworld extra): the MT10 policy
(models/checkpoints/vla-mt10.pt), a buffer from MT10 rollouts, 500 episodes = the benchmark's 50
seeded variations of each of its 10 tasks, results under bench/results/mt10 (per task as well).

The benchmarks, their suites, episodes and folders are qvla-reproduce's registry (models/reproduce.py
BENCHMARKS); their rows are bench/configs.py's. Stages, each writing its own small JSON under --out
(models and buffers go to --build), one module each (bench/stage_<name>.py, its `run(b)`):
    export    qvla-export of the checkpoint (once per denoising-step count)   export.sN.json
    calib     qvla-calib on the float model: the one buffer every config uses  calib.json
    compile   qvla-compile per config / ORT's quantizers for the baselines    compile/<config>.json
    latency   every model's chunk latency, interleaved in one process          latency.json
    scale     bench.scale: the compiler on a >= 100M-parameter random VLA     scale.json
    eval      closed loop per config and suite (qvla-eval protocol)           eval/<config>/<suite>.json
    report    summary.json, RESULTS.md and the PNG plots from the JSONs above
              (also refreshed after each config's evaluation, so partial results are readable)
With --resume a stage is skipped when its JSON exists with the same key (a hash of its command and
of the sha256 of every input file) and its artifacts are still in --build; anything whose inputs
changed is redone, and so is everything downstream of it (their keys contain those hashes);
bench/resume.py holds that rule.

Per-step action error: for each executed step, |a - a_FP32| averaged over the 4 action dims, with
a_FP32 from the float model on the very same feeds (qvla-eval --reference); the mean over steps is
qvla-eval's `action_error.mean_abs` (checked), the 95th percentile is over the same steps.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from bench import stage_calib, stage_compile, stage_eval, stage_export, stage_latency, stage_report, stage_scale
from bench.configs import CONFIGS, MT10_CONFIGS
from bench.context import Bench, default_checkpoint
from bench.resume import REPO, log
from qvla_compiler.models.reproduce import BENCHMARKS
from qvla_compiler.runtime.envs import SUITES

STAGES = {"export": stage_export.run, "calib": stage_calib.run, "compile": stage_compile.run,
          "latency": stage_latency.run, "scale": stage_scale.run, "eval": stage_eval.run, "report": stage_report.run}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--benchmark", choices=tuple(BENCHMARKS), default="tabletop",
                   help="tabletop: the four bundled suites (default); mt10: Meta-World's MT10 (the metaworld extra)")
    p.add_argument("--episodes", type=int, default=None,
                   help="episodes per suite (default 100; 500 for mt10, 50 per task)")
    p.add_argument("--suites", default="all", help="all, or a comma list of spatial,object,goal,long (mt10: mt10)")
    p.add_argument("--configs", default="all", help="all (mt10: " + ",".join(MT10_CONFIGS) + "), or a comma list "
                                                    "of: " + ",".join(CONFIGS))
    p.add_argument("--checkpoint", default=None, help="VLA checkpoint (default models/checkpoints/vla.pt, "
                                                       "else runs/vla/policy.pt; mt10: models/checkpoints/vla-mt10.pt)")
    p.add_argument("--out", default=None, help="results folder (default bench/results, mt10: bench/results/mt10)")
    p.add_argument("--build", default=None, help="models and buffers (default build/bench, mt10: build/bench-mt10)")
    p.add_argument("--resume", action="store_true", help="skip stages whose result is present and still valid")
    p.add_argument("--stages", default=None, help="comma list of " + ",".join(STAGES) + " (default all; mt10: all but scale)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="ORT threads for calibration rollouts and evaluation")
    p.add_argument("--jobs", type=int, default=1, help="eval stage: configs split over this many processes "
                                                       "(2 on a 2-core machine with --threads 1)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="eval stage: every (config, suite) evaluation a Ray task of one core, on the cluster at "
                        "ADDRESS (its nodes must see this repo, --out and --build at the same paths) or on a local "
                        "instance with a worker per core (pip install -e .[ray]); --jobs is the fallback without Ray")
    p.add_argument("--lane", default="", help=argparse.SUPPRESS)  # a --jobs worker's configs
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: each suite's)")
    p.add_argument("--calib-samples", type=int, default=128)
    p.add_argument("--calib-per-task", type=int, default=5)
    p.add_argument("--latency-reps", type=int, default=40)
    p.add_argument("--latency-threads", type=int, nargs="+", default=[1, 2])
    return p


def parse_args(argv=None) -> argparse.Namespace:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser()
    args = p.parse_args(argv)
    args.command = " ".join(["python", "-m", "bench.run", *argv])
    recipe = BENCHMARKS[args.benchmark]
    bench = recipe["bench"]
    suites = SUITES if args.benchmark == "tabletop" else recipe["suites"]  # the tabletop's in SUITES' order
    rows = MT10_CONFIGS if args.benchmark == "mt10" else CONFIGS  # a public benchmark's rows: bench/configs.py
    args.checkpoint = args.checkpoint or default_checkpoint(args.benchmark)
    args.episodes = args.episodes or recipe["episodes"]
    args.out, args.build = args.out or str(REPO / bench["out"]), args.build or str(REPO / bench["build"])
    args.suites = list(suites) if args.suites == "all" else args.suites.split(",")
    args.configs = list(rows) if args.configs == "all" else args.configs.split(",")
    args.stages = args.stages.split(",") if args.stages else [n for n in STAGES if n not in bench["skip"]]
    for values, allowed, what in ((args.suites, suites, "suite"), (args.configs, CONFIGS, "config"),
                                  (args.stages, STAGES, "stage")):
        bad = [v for v in values if v not in allowed]
        if bad:
            p.error(f"unknown {what}(s) {', '.join(bad)}; choose from {', '.join(allowed)}")
    if args.episodes < 1 or args.latency_reps < 1 or args.jobs < 1:
        p.error("--episodes, --latency-reps and --jobs must be >= 1")
    if args.ray and args.jobs > 1:
        p.error("--ray and --jobs both spread the evaluations: give one")
    if "fp32" not in args.configs:  # every ratio and every reference needs the teacher
        args.configs.insert(0, "fp32")
    if "export" in args.stages and not Path(args.checkpoint).is_file():
        p.error(f"checkpoint not found: {args.checkpoint}")
    return args


def _log_termination(signum, frame):
    log(f"terminated by signal {signum}; rerun the same command with --resume to continue")
    raise SystemExit(128 + signum)


def main(argv=None) -> int:
    args = parse_args(argv)
    b = Bench(args)
    if __name__ == "__main__":  # a background run says why it stopped
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
            signal.signal(sig, _log_termination)
    log(args.command)
    for name, run in STAGES.items():
        if name in args.stages:
            run(b)
    return 0


if __name__ == "__main__":
    sys.exit(main())
