"""qvla-calib: record a calibration buffer from closed-loop rollouts of the float policy.

For every suite and task, up to ``--per-task`` episodes of the model itself are run (seeds
S, S+1, ... per task; the default S = 500000 keeps clear of the evaluation seeds 0.. and of the
training demonstrations' seeds >= 1000000). Every chunk's complete feed dict (observation inputs
*and* the noise the model was given) is a candidate sample; ``--samples`` of them are drawn
without replacement (seeded) and written, in the order they were recorded, as an .npz whose keys
are the model's input names and whose axis 0 concatenates the samples along the batch axis
(the format qvla_compiler.core.calib_buffer reads), deflated. The file is written to a temporary name
beside the destination and renamed into place when complete.

With ``--lerobot-dataset DATASET`` the model is the folder ``qvla-export --lerobot DIR -o OUT`` wrote
(OUT, or OUT/contract.json): ``--frames`` frames spread over the dataset's episodes (seeded) run
through the policy's own preprocessing and the exported float graphs, and every graph's feeds are
recorded: ``-o buffer.npz`` writes buffer.prefix.npz (one sample a frame), buffer.denoise.npz (one
a denoise step: frames x steps), buffer.chunk.npz when OUT has the unrolled chunk graph, and
buffer.json, the provenance (dataset, frames, seed, the policy's and graphs' hashes).
runtime/lerobot_runner.py.

Exit status: 0 on success; 2 with one line on stderr for bad input.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from qvla_compiler.core import io_contract
from qvla_compiler.core.atomic import save_npz_atomic, write_json_atomic
from qvla_compiler.core.cli_guard import OneLineParser, parse_args, run_guarded
from qvla_compiler.core.errors import QvlaInputError
# imported before anything that may import mujoco: it selects the headless GL backend (EGL)
from qvla_compiler.runtime.envs import STREAMS, SUITE_CHOICES, make_env, suite_instructions, suites_named
from qvla_compiler.runtime import lerobot_runner as lr
from qvla_compiler.runtime.contract import EXECUTE
from qvla_compiler.runtime.evaluate import show_progress
from qvla_compiler.runtime.lerobot_contract import load_contract
from qvla_compiler.runtime.policy import OnnxPolicy, run_episode

DEFAULT_SEED = 500_000


def build_parser():
    p = OneLineParser(prog="qvla-calib", description="Record a calibration buffer (model input feeds) from float-model rollouts.")
    p.add_argument("model", help="float ONNX policy (with --lerobot-dataset: the qvla-export --lerobot output folder)")
    p.add_argument("-o", "--output", required=True, help="calibration buffer to write (.npz); required")
    p.add_argument("--samples", type=int, default=128, help="number of samples (default: %(default)s)")
    p.add_argument("--per-task", type=int, default=5, help="at most this many episodes per task (default: %(default)s)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help="first episode seed, clear of the evaluation and training seeds (default: %(default)s)")
    p.add_argument("--suite", choices=SUITE_CHOICES, default="all",
                   help="all = the four tabletop suites; mt10 = Meta-World's MT10 (the metaworld extra) "
                        "(default: %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads (default: %(default)s)")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the suite's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (there is none when stderr is not a terminal)")
    g = p.add_argument_group("a LeRobot policy (qvla-export --lerobot) calibrated on its own dataset")
    g.add_argument("--lerobot-dataset", metavar="DATASET", help="a local LeRobotDataset folder (meta/info.json, "
                   "data/; PNG images; videos need a working torchvision or torchcodec) (default: none, the "
                   "simulated suites)")
    g.add_argument("--lerobot", metavar="DIR", help="the LeRobot policy folder (default: the one the export's "
                   "contract.json names)")
    g.add_argument("--frames", type=int, default=32, help="dataset frames to record (default: %(default)s)")
    g.add_argument("--episodes", help="comma-separated episode indices to draw frames from (default: all)")
    return p


def parse_episodes(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        episodes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise QvlaInputError(f"--episodes must be comma-separated integers, got {text!r}") from None
    if not episodes or min(episodes) < 0:
        raise QvlaInputError(f"--episodes must list episode indices >= 0, got {text!r}")
    return episodes


def run_lerobot(args) -> int:
    """qvla-calib OUT --lerobot-dataset DATASET -o buffer.npz: the buffers of every exported graph."""
    if args.seed < 0:
        raise QvlaInputError(f"--seed must be >= 0, got {args.seed}")
    contract, base = load_contract(args.model)
    episodes = parse_episodes(args.episodes)
    paths = lr.buffer_paths(args.output, contract["graphs"])
    provenance = lr.provenance_path(args.output)
    graphs = [(f"the {g} graph", base / e["file"]) for g, e in contract["graphs"].items()]
    io_contract.check_output_paths({**{f"-o ({g})": p for g, p in paths.items()}, "-o (provenance)": provenance},
                                   graphs + [("the contract", base / "contract.json")], create_folders=False)
    arrays, record = lr.record_buffers(args.model, args.lerobot_dataset, args.frames, args.seed, args.lerobot,
                                       episodes, threads=args.threads, progress=show_progress(args))
    for graph, path in paths.items():
        save_npz_atomic(path, arrays[graph], compressed=True)
        record["graphs"][graph]["buffer"] = str(path)
    record["command"] = ["qvla-calib", *args.argv]
    write_json_atomic(provenance, record)
    for graph, path in paths.items():
        a = arrays[graph]
        print(f"wrote {path}: {record['samples'][graph]} samples for {graph} ({len(a)} inputs, "
              f"{sum(v.nbytes for v in a.values()) / 2**20:.1f} MiB)")
    print(f"wrote {provenance}: {len(record['frames'])} frames of {record['dataset']['total_frames']} in "
          f"{record['dataset']['total_episodes']} episodes, seed {args.seed}")
    return 0


def record_feeds(policy: OnnxPolicy, suites, per_task: int, seed: int, max_steps: int | None = None,
                 progress: bool = True) -> list[dict[str, np.ndarray]]:
    """The feed dict of every chunk of ``per_task`` episodes per task, in rollout order (a progress bar,
    with ``progress``, only when stderr is a terminal)."""
    n_episodes = per_task * sum(len(suite_instructions(s)) for s in suites)
    feeds: list[dict[str, np.ndarray]] = []
    kwargs = {} if max_steps is None else {"max_episode_steps": max_steps}
    with tqdm(total=n_episodes, desc="qvla-calib", unit="ep", disable=None if progress else True,
              file=sys.stderr) as bar:  # None: tqdm's own check, off unless stderr is a terminal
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
    if args.lerobot_dataset is not None:
        return run_lerobot(args)
    if args.lerobot is not None:
        raise QvlaInputError("--lerobot needs --lerobot-dataset (the dataset to calibrate on)")
    if args.samples < 1:
        raise QvlaInputError(f"--samples must be >= 1, got {args.samples}")
    if args.per_task < 1:
        raise QvlaInputError(f"--per-task must be >= 1, got {args.per_task}")
    if args.seed < 0:
        raise QvlaInputError(f"--seed must be >= 0, got {args.seed}")
    if args.max_steps is not None and args.max_steps < 1:
        raise QvlaInputError(f"--max-steps must be >= 1, got {args.max_steps}")
    out = Path(args.output)
    io_contract.check_output_paths({"-o": out}, io_contract.model_files(args.model), create_folders=False)
    policy = OnnxPolicy(args.model, threads=args.threads)
    feeds = record_feeds(policy, suites_named(args.suite), args.per_task, args.seed, args.max_steps,
                         progress=show_progress(args))
    arrays = select_samples(feeds, args.samples, args.seed)
    save_npz_atomic(out, arrays, compressed=True)  # rendered frames deflate well (docs/design-notes.md)
    shapes = ", ".join(f"{k} {tuple(v.shape)} {v.dtype}" for k, v in arrays.items())
    print(f"wrote {out}: {args.samples} samples of {len(feeds)} recorded ({shapes})")
    return 0


def main(argv=None) -> int:
    """Exit status: 0; 2 bad input or usage (one line); 1 internal error (one line, --debug for the
    traceback); 143 / 130 on SIGTERM / SIGINT."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(build_parser(), argv)
    args.argv = argv
    return run_guarded("qvla-calib", lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
