"""MT10's scripted experts under two MuJoCo versions: the one the project resolves and Meta-World's pin.

metaworld 3.1.1 pins mujoco==3.3.0; the project installs it without dependencies and runs it on
the mujoco `sim` resolves (4.x), with the one eq_data fix runtime/envs/metaworld_mt10.py makes.
This script runs the same expert episodes (seeds 10 v + task, v = 0..N-1: variation v of each
task) under each interpreter given, each with its own mujoco, and writes the per-task success and
episode lengths side by side:

    python bench/mujoco_versions.py --python python /path/to/venv-mujoco-3.3/bin/python --episodes 5

(a venv with `pip install mujoco==3.3.0` and the project `pip install --no-deps -e .`).
Writes bench/results/mujoco_versions.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from qvla_compiler.core.atomic import write_json_atomic, write_text_atomic

BENCH = Path(__file__).resolve().parent


def run_expert(python: str, episodes: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "expert.json"
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        subprocess.run([python, "-m", "qvla_compiler.runtime.envs.metaworld_expert", "--episodes", str(episodes),
                        "--out", str(out)], check=True, env=env, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def markdown(runs: list[dict], command: str) -> str:
    head = " | ".join(f"mujoco {r['mujoco']}: solved, mean steps" for r in runs)
    lines = ["# MT10's scripted experts under two MuJoCo versions", "", f"Command: `{command}`", "",
             f"| task | {head} |", "|---|" + "---|" * len(runs)]
    for k, task in enumerate(runs[0]["tasks"]):
        cells = []
        for r in runs:
            t = r["tasks"][k]
            cells.append(f"{t['successes']}/{t['episodes']}, {sum(t['steps']) / len(t['steps']):.1f}")
        lines.append(f"| {task['task']} | " + " | ".join(cells) + " |")
    totals = " | ".join(f"{sum(t['successes'] for t in r['tasks'])}/{sum(t['episodes'] for t in r['tasks'])}"
                        for r in runs)
    lines.append(f"| all | {totals} |")
    same = all(r["tasks"] == runs[0]["tasks"] for r in runs[1:])
    lines += ["", "Identical episodes (success and length of every one) under every version: "
              f"{'yes' if same else 'no'}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--python", nargs="+", required=True, help="interpreters, each with its own mujoco")
    p.add_argument("--episodes", type=int, default=5, help="per task (default 5)")
    p.add_argument("--out", default=str(BENCH / "results" / "mujoco_versions"))
    args = p.parse_args(argv)
    command = "python bench/mujoco_versions.py " + " ".join(sys.argv[1:] if argv is None else argv)
    runs = [run_expert(py, args.episodes) for py in args.python]
    write_json_atomic(Path(args.out + ".json"), {"command": command, "runs": runs})
    write_text_atomic(Path(args.out + ".md"), markdown(runs, command))
    print(markdown(runs, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
