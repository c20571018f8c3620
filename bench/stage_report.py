"""Stage report: each config's suites pooled (eval/<config>/pooled.json), then summary.json,
RESULTS.md and the PNG plots from the stage JSONs (also refreshed after each config's evaluation,
so partial results are readable)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench import plots
from bench.configs import Config
from bench.context import Bench
from bench.report import markdown
from bench.resume import REPO, log, pool_key, read_json, run_once, write_json
from bench.summary import summarize
from qvla_compiler.core.atomic import write_text_atomic
from qvla_compiler.runtime.stats import wilson_interval


def _pooled(config: Config, parts: dict, key: str) -> dict | None:
    succ, eps = sum(p["successes"] for p in parts.values()), sum(p["episodes"] for p in parts.values())
    payload = {"stage": "pool", "config": config.name, "key": key, "suites": list(parts),
               "successes": succ, "episodes": eps, "success_rate": succ / eps, "ci95": list(wilson_interval(succ, eps)),
               "average_success_rate": float(np.mean([p["success_rate"] for p in parts.values()]))}
    if all("per_step_error" in p for p in parts.values()):
        files = [REPO / p["per_step_error"]["file"] if not Path(p["per_step_error"]["file"]).is_absolute()
                 else Path(p["per_step_error"]["file"]) for p in parts.values()]
        if not all(f.exists() for f in files):
            log(f"pool: per-step error files of {config.name} are missing; rerun its eval stage")
            return None
        err = np.concatenate([np.load(f) for f in files]).astype(np.float64)
        payload["per_step_error"] = {"mean": float(err.mean()), "p95": float(np.percentile(err, 95)), "count": int(err.size)}
    return payload


def pool_one(b: Bench, config: Config) -> None:
    """Every suite of a config together: pooled success and the per-step error over all suites' steps."""
    parts = {s: read_json(b.out / "eval" / config.name / f"{s}.json") for s in b.args.suites}
    if any(p is None for p in parts.values()):
        return
    key = pool_key(b.args.suites, parts)
    run_once(b, b.out / "eval" / config.name / "pooled.json", key, lambda: _pooled(config, parts, key))


def run(b: Bench) -> None:
    for config in b.configs:
        pool_one(b, config)
    summary = summarize(b)
    summary["bench_command"] = b.args.command
    write_json(b.out / "summary.json", summary)
    write_text_atomic(b.out / "RESULTS.md", markdown(summary))
    plots.make_all(summary, b.out)
    log(f"report: {b.out / 'RESULTS.md'}")
