"""qvla-calib: record a calibration buffer from closed-loop rollouts of the float policy.

For every suite and task, up to ``--per-task`` episodes of the model itself are run (seeds
S, S+1, ... per task; the default S = 500000 keeps clear of the evaluation seeds 0.. and of the
training demonstrations' seeds >= 1000000). Every chunk's complete feed dict (observation inputs
*and* the noise the model was given) is a candidate sample; ``--samples`` of them are drawn
without replacement (seeded) and written, in the order they were recorded, as an .npz whose keys
are the model's input names and whose axis 0 concatenates the samples along the batch axis
(the format qvla_compiler.core.calib_buffer reads), deflated. The file is written to a temporary name
beside the destination and renamed into place when complete.

Exit status: 0 on success; 2 with one line on stderr for bad input.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from qvla_compiler.core.atomic import save_npz_atomic
from qvla_compiler.core.errors import QvlaInputError
# imported before anything that may import mujoco: it selects the headless GL backend (EGL)
from qvla_compiler.runtime.envs import STREAMS, SUITE_CHOICES, make_env, suite_instructions, suites_named
from qvla_compiler.runtime.contract import EXECUTE
from qvla_compiler.runtime.evaluate import OneLineParser
from qvla_compiler.runtime.policy import OnnxPolicy, run_episode

DEFAULT_SEED = 500_000


def build_parser():
    p = OneLineParser(prog="qvla-calib", description="Record a calibration buffer (model input feeds) from float-model rollouts.")
    p.add_argument("model", help="float ONNX policy")
    p.add_argument("-o", "--output", required=True, help="calibration buffer to write (.npz)")
    p.add_argument("--samples", type=int, default=128, help="number of samples (default 128)")
    p.add_argument("--per-task", type=int, default=5, help="at most this many episodes per task (default 5)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"first episode seed (default {DEFAULT_SEED})")
    p.add_argument("--suite", choices=SUITE_CHOICES, default="all",
                   help="all = the four tabletop suites (default); mt10 = Meta-World's MT10 (the metaworld extra)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the suite's)")
    p.add_argument("--no-progress", action="store_true")
    return p


def record_feeds(policy: OnnxPolicy, suites, per_task: int, seed: int, max_steps: int | None = None,
                 progress: bool = True) -> list[dict[str, np.ndarray]]:
    """The feed dict of every chunk of ``per_task`` episodes per task, in rollout order."""
    from tqdm import tqdm

    n_episodes = per_task * sum(len(suite_instructions(s)) for s in suites)
    feeds: list[dict[str, np.ndarray]] = []
    kwargs = {} if max_steps is None else {"max_episode_steps": max_steps}
    with tqdm(total=n_episodes, desc="qvla-calib", unit="ep", disable=not progress, file=sys.stderr) as bar:
        for suite in suites:
            env = make_env(suite, **kwargs)
            for task in range(len(suite_instructions(suite))):
                for k in range(per_task):
                    run_episode(env, seed + k, policy, EXECUTE, record=feeds.append,
                                stream=STREAMS.index(suite), task=task)
                    bar.update(1)
            env.close()
    return feeds


def select_samples(feeds: list[dict[str, np.ndarray]], samples: int, seed: int) -> dict[str, np.ndarray]:
    """``samples`` feeds drawn without replacement (kept in recording order), stacked on axis 0."""
    if len(feeds) < samples:
        raise QvlaInputError(f"the rollouts gave only {len(feeds)} samples, fewer than --samples {samples}; "
                             "raise --per-task")
    idx = np.sort(np.random.default_rng(seed).choice(len(feeds), size=samples, replace=False))
    return {k: np.concatenate([feeds[i][k] for i in idx], axis=0) for k in feeds[0]}




def run(args) -> int:
    if args.samples < 1:
        raise QvlaInputError(f"--samples must be >= 1, got {args.samples}")
    if args.per_task < 1:
        raise QvlaInputError(f"--per-task must be >= 1, got {args.per_task}")
    if args.seed < 0:
        raise QvlaInputError(f"--seed must be >= 0, got {args.seed}")
    if args.max_steps is not None and args.max_steps < 1:
        raise QvlaInputError(f"--max-steps must be >= 1, got {args.max_steps}")
    from qvla_compiler.core import io_contract

    out = Path(args.output)
    io_contract.check_output_paths({"-o": out}, io_contract.model_files(args.model), create_folders=False)
    policy = OnnxPolicy(args.model, threads=args.threads)
    feeds = record_feeds(policy, suites_named(args.suite), args.per_task, args.seed, args.max_steps,
                         progress=not args.no_progress)
    arrays = select_samples(feeds, args.samples, args.seed)
    save_npz_atomic(out, arrays, compressed=True)  # rendered frames deflate ~40x: a buffer to keep or ship
    shapes = ", ".join(f"{k} {tuple(v.shape)} {v.dtype}" for k, v in arrays.items())
    print(f"wrote {out}: {args.samples} samples of {len(feeds)} recorded ({shapes})")
    return 0


def main(argv=None) -> int:
    """Exit status: 0; 2 bad input or usage (one line); 1 internal error (one line, --debug for the
    traceback); 143 / 130 on SIGTERM / SIGINT."""
    from qvla_compiler.core.cli_guard import parse_args, run_guarded

    args = parse_args(build_parser(), sys.argv[1:] if argv is None else argv)
    return run_guarded("qvla-calib", lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
