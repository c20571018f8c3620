"""Run an exported (and compiled) LeRobot policy: one observation in, an action chunk out.

    from qvla_compiler.runtime.lerobot_runner import LeRobotRunner

    runner = LeRobotRunner("out", graphs={"prefix": "out/prefix.w4a8.onnx", "denoise": "out/denoise.w4a8.onnx"},
                           dataset_stats=stats)          # stats: only when the policy folder has no processor files
    actions = runner({"observation.images.top": image, "observation.state": state, "task": "pick the cube"})
    # actions: (chunk, action_dim) float32 in the dataset's units

``out`` is the folder ``qvla-export --lerobot DIR -o out`` wrote (its contract.json); ``graphs`` replaces
any of its graphs by another file (a compiled one); a graph not named runs as exported. With a
``chunk`` graph given (``--unroll``) the runner calls it once a chunk; otherwise the prefix graph once
and the denoise graph at every step of the policy's sampling loop (contract["sampling"]).

Around the graphs it runs the policy's own LeRobot code, in PyTorch on the CPU: the preprocessor
pipeline (batch axis, tokenizer, normalization: the policy folder's ``policy_preprocessor.json`` when
it has one, else built from its config with ``dataset_stats``), the policy's own image preparation
(SmolVLA's or pi's: resize with padding, [-1, 1]) and state padding, and after them the unpadding and the postprocessor
(unnormalization). The tokenizer pads to ``tokenizer_max_length`` (the graphs' fixed language length;
the padded positions are masked, so the actions are those of LeRobot's default longest-padding).

Images: (C, H, W) float in [0, 1] (what a LeRobotDataset gives) or (H, W, C) uint8. Noise: ``noise``
(chunk, padded action dim) or drawn from ``default_rng(seed)``.

The dataset side (qvla-calib / qvla-eval ``--lerobot-dataset``): ``open_dataset`` (a local
LeRobotDataset, checked against the policy's input features), ``select_frames`` (N frames spread over
the episodes, seeded), ``frame_noise`` (the noise of frame i, the same for every graph set).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import time
import types
from pathlib import Path

import numpy as np
from tqdm import tqdm

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.hashing import file_sha256
from qvla_compiler.runtime.latency import ort_session
from qvla_compiler.runtime.lerobot_contract import load_config, load_contract
from qvla_compiler.runtime.lerobot_env import import_lerobot


class LeRobotRunner:
    def __init__(self, export: str | os.PathLike, graphs: dict[str, str | os.PathLike] | None = None, *,
                 lerobot_dir: str | os.PathLike | None = None, dataset_stats: dict | None = None, threads: int = 2):
        self.contract, base = load_contract(export)
        graphs = dict(graphs or {})
        unknown = sorted(set(graphs) - set(self.contract["graphs"]))
        if unknown:
            raise QvlaInputError(f"graph {unknown[0]!r} is not in {base}/contract.json "
                                 f"(it has {', '.join(self.contract['graphs'])})")
        self.files = {name: Path(graphs.get(name, base / entry["file"])) for name, entry in self.contract["graphs"].items()}
        self.mode = "chunk" if "chunk" in graphs else "steps"
        used = ["chunk"] if self.mode == "chunk" else ["prefix", "denoise"]
        for name in used:
            if not self.files[name].is_file():
                raise QvlaInputError(f"the {name} graph {self.files[name]} does not exist")
        self.folder = Path(lerobot_dir or self.contract["policy"]["folder"])
        self.config = load_config(self.folder)
        if self.config.type != self.contract["policy"]["type"]:
            raise QvlaInputError(f"{self.folder}: a {self.config.type} policy, the contract is of a "
                                 f"{self.contract['policy']['type']}")
        self.preprocessor, self.postprocessor = make_processors(self.config, self.folder, dataset_stats)
        # spinning off: between the graphs' runs the CPU goes to preprocessing, not to idle ORT threads
        self.sessions = {name: ort_session(self.files[name], threads) for name in used}
        self.latencies: list[float] = []  # seconds of the graphs' part of each chunk

    @property
    def graph_files(self) -> dict[str, Path]:
        return {name: self.files[name] for name in self.sessions}

    # --- observation -> the prefix graph's inputs ---

    def observation_inputs(self, observation: dict) -> dict[str, np.ndarray]:
        """The graphs' observation inputs (batch 1) for one observation, by the policy's own preprocessing:
        the prefix graph's, and ``state`` where the policy reads it (SmolVLA's prefix, pi0's denoise step)."""
        import torch  # optional: the runtime imports torch only to run a LeRobot policy

        obs = self.contract["observation"]
        needed = list(obs["images"]) + ([obs["state"]] if obs["state"] else [])
        missing = [k for k in needed + ["task"] if k not in observation]
        if missing:
            raise QvlaInputError(f"the observation has no {missing[0]!r} (the policy reads {', '.join(needed)} and task)")
        raw = {k: _image_tensor(observation[k]) for k in obs["images"]}
        if obs["state"]:
            raw[obs["state"]] = torch.as_tensor(np.asarray(observation[obs["state"]], dtype=np.float32))
        raw["task"] = observation["task"]
        batch = self.preprocessor(raw)
        with torch.no_grad():
            images, masks, state = _prepare(self.config, batch, obs["state"])
        inputs = {f"image_{i}": img.numpy().astype(np.float32) for i, img in enumerate(images)}
        inputs["image_masks"] = torch.stack(masks, dim=1).numpy().astype(bool)
        inputs["lang_tokens"] = batch["observation.language.tokens"].numpy().astype(np.int64)
        inputs["lang_masks"] = batch["observation.language.attention_mask"].numpy().astype(bool)
        if state is not None:
            inputs["state"] = state.numpy().astype(np.float32)
        return inputs

    # --- the graphs ---

    def sample(self, inputs: dict[str, np.ndarray], noise: np.ndarray, record=None) -> np.ndarray:
        """The normalized, padded action chunk (1, chunk, padded dim). ``record(graph, feed)`` sees every
        graph feed (the prefix's once, the denoise step's at every step; the chunk graph's once)."""
        start = time.perf_counter()
        noise = np.asarray(noise, dtype=np.float32).reshape(1, *np.shape(noise)[-2:])
        if self.mode == "chunk":
            feed = self._feed("chunk", {**inputs, "noise": noise})
            if record:
                record("chunk", feed)
            out = self._run("chunk", feed)[0]
            self.latencies.append(time.perf_counter() - start)
            return out
        feed = self._feed("prefix", inputs)
        if record:
            record("prefix", feed)
        prefix_names = [o["name"] for o in self.contract["graphs"]["prefix"]["outputs"]]
        kv = dict(zip(prefix_names, self._run("prefix", feed)))
        sampling = self.contract["sampling"]
        dt = np.float32(sampling["dt"])
        x = noise
        for t in sampling["time"]:
            feed = self._feed("denoise", {**inputs, "x_t": x, "timestep": np.full((x.shape[0],), t, dtype=np.float32), **kv})
            if record:
                record("denoise", feed)
            x = x + dt * self._run("denoise", feed)[0]
        self.latencies.append(time.perf_counter() - start)
        return x

    def _feed(self, name: str, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The inputs graph ``name`` reads, from ``values``."""
        return {i.name: values[i.name] for i in self.sessions[name].get_inputs()}

    def _run(self, name: str, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.sessions[name].run(None, feed)

    # --- actions out ---

    def postprocess(self, actions: np.ndarray) -> np.ndarray:
        """(1, chunk, padded) normalized -> (chunk, action dim) in the dataset's units (LeRobot's postprocessor)."""
        import torch  # optional: the runtime imports torch only to run a LeRobot policy

        out = torch.from_numpy(np.ascontiguousarray(actions[:, :, : self.contract["action"]["dim"]]))
        if self.config.type == "smolvla" and getattr(self.config, "adapt_to_pi_aloha", False):
            from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # optional: the lerobot extra

            out = SmolVLAPolicy._pi_aloha_encode_actions(types.SimpleNamespace(config=self.config), out)
        return self.postprocessor(out).numpy()[0].astype(np.float32)

    def noise(self, seed: int = 0) -> np.ndarray:
        a = self.contract["action"]
        return np.random.default_rng(seed).standard_normal((a["chunk"], a["padded_dim"]), dtype=np.float32)

    def __call__(self, observation: dict, noise: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
        """The action chunk (chunk, action dim) for one observation."""
        noise = self.noise(seed) if noise is None else noise
        return self.postprocess(self.sample(self.observation_inputs(observation), noise))


def _prepare(config, batch: dict, state_key: str | None):
    """(images, image masks, the graphs' state input or None) of a preprocessed batch, by the policy's own
    methods (they read only ``self.config``, and pi's the parameters' device)."""
    import torch  # optional: the runtime imports torch only to run a LeRobot policy

    owner = types.SimpleNamespace(config=config, parameters=lambda: iter([torch.zeros(())]))
    if config.type == "smolvla":
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # optional: the lerobot extra

        if getattr(config, "adapt_to_pi_aloha", False):
            batch[state_key] = SmolVLAPolicy._pi_aloha_decode_state(owner, batch[state_key])
        images, masks = SmolVLAPolicy.prepare_images(owner, batch)
        return images, masks, SmolVLAPolicy.prepare_state(owner, batch)
    if config.type == "pi0":
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy  # optional: the lerobot extra

        images, masks = PI0Policy._preprocess_images(owner, batch)
        return images, masks, PI0Policy.prepare_state(owner, batch)
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy  # optional: the lerobot extra

    images, masks = PI05Policy._preprocess_images(owner, batch)
    return images, masks, None  # pi0.5's state is in its prompt (the preprocessor's tokens)




def _image_tensor(image):
    import torch  # optional: the runtime imports torch only to run a LeRobot policy

    array = image.numpy() if hasattr(image, "numpy") else np.asarray(image)
    if array.dtype == np.uint8:  # (H, W, C) uint8, as a camera gives it
        if array.ndim != 3 or array.shape[-1] not in (1, 3):
            raise QvlaInputError(f"a uint8 image must be (H, W, 3), got {array.shape}")
        array = array.transpose(2, 0, 1).astype(np.float32) / 255.0
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def make_processors(config, folder: Path, dataset_stats: dict | None):
    """LeRobot's pre/postprocessor of the policy: the folder's saved pipelines (policy_preprocessor.json,
    their normalization stats) when it has them, else built from the config with ``dataset_stats``.
    The tokenizer pads to tokenizer_max_length (the graphs' language length)."""
    from lerobot.policies.factory import make_pre_post_processors  # optional: the lerobot extra
    from lerobot.processor import TokenizerProcessorStep  # optional: the lerobot extra

    saved = (folder / "policy_preprocessor.json").is_file()
    if not saved and dataset_stats is None:
        raise QvlaInputError(f"{folder} has no policy_preprocessor.json (the normalization stats lerobot-train saves): "
                             "give the dataset's stats (--lerobot-dataset, or dataset_stats=LeRobotDatasetMetadata.stats)")
    kwargs = {"dataset_stats": dataset_stats} if dataset_stats is not None else {}
    try:
        pre, post = make_pre_post_processors(config, pretrained_path=str(folder) if saved else None, **kwargs)
    except OSError as exc:  # the tokenizer it names is neither a folder nor in the Hugging Face cache
        where = "its policy_preprocessor.json" if saved else f"LeRobot's {config.type} preprocessor"
        raise QvlaInputError(f"{folder}: the tokenizer {where} names is not readable offline (a local folder, or a "
                             f"hub id in the Hugging Face cache): {' '.join(str(exc).split())[:200]}") from None
    for step in pre.steps:
        if isinstance(step, TokenizerProcessorStep):
            step.padding, step.max_length, step.truncation = "max_length", int(config.tokenizer_max_length), True
    return pre, post


# --- a local LeRobotDataset ---

def open_dataset(root: str | os.PathLike, contract: dict):
    """The LeRobotDataset at ``root`` (read offline), checked to hold every input feature of the policy."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise QvlaInputError(f"--lerobot-dataset {root}: not a LeRobotDataset folder (no meta/info.json)")
    import_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # optional: the lerobot extra

    logging.getLogger().setLevel(logging.ERROR)  # lerobot logs its decoder choice on every open
    with contextlib.redirect_stderr(io.StringIO()):
        dataset = LeRobotDataset(f"local/{root.name}", root=root)
    obs = contract["observation"]
    needed = list(obs["images"]) + ([obs["state"]] if obs["state"] else [])
    missing = [k for k in needed if k not in dataset.meta.features]
    if missing:
        have = sorted(k for k in dataset.meta.features if k.startswith("observation"))
        raise QvlaInputError(f"--lerobot-dataset {root} has no {missing[0]!r} (the policy reads {', '.join(needed)}; "
                             f"the dataset has {', '.join(have) or 'no observation features'})")
    return dataset


def episode_ranges(dataset, episodes: list[int] | None = None) -> list[tuple[int, int, int]]:
    """(episode index, first frame, end frame) of every episode (or of ``episodes``), global frame indices."""
    meta = dataset.meta.episodes
    table = list(zip(meta["episode_index"], meta["dataset_from_index"], meta["dataset_to_index"]))
    ranges = [(int(e), int(a), int(b)) for e, a, b in table]
    if episodes is not None:
        known = {e for e, _, _ in ranges}
        absent = [e for e in episodes if e not in known]
        if absent:
            raise QvlaInputError(f"--episodes: the dataset has no episode {absent[0]} (it has {len(ranges)}: "
                                 f"{min(known)}..{max(known)})")
        ranges = [r for r in ranges if r[0] in set(episodes)]
    return ranges


def select_frames(ranges: list[tuple[int, int, int]], n: int, seed: int, exclude=()) -> list[int]:
    """``n`` global frame indices spread over the episodes: as even a share per episode as n allows
    (episodes chosen evenly when n is below their count), each episode's share one frame per equal
    bin of it, drawn by ``default_rng(seed)``; frames in ``exclude`` are never chosen. Sorted."""
    exclude = set(int(i) for i in exclude)
    available = sum(len([f for f in range(a, b) if f not in exclude]) for _, a, b in ranges)
    if n < 1:
        raise QvlaInputError(f"--frames must be >= 1, got {n}")
    if n > available:
        raise QvlaInputError(f"--frames {n}: the dataset has only {available} frames"
                             + (" outside the calibration frames" if exclude else "")
                             + f" in {len(ranges)} episode(s)")
    rng = np.random.default_rng(seed)
    every = ranges
    if n < len(ranges):
        ranges = [ranges[i] for i in np.unique(np.linspace(0, len(ranges) - 1, n).round().astype(int))]
    shares = [n // len(ranges) + (i < n % len(ranges)) for i in range(len(ranges))]
    chosen: list[int] = []
    carry = 0  # what short episodes could not take passes to the next
    for (_, a, b), share in zip(ranges, shares):
        frames = [f for f in range(a, b) if f not in exclude]
        take = min(share + carry, len(frames))
        carry += share - take
        if take:
            chosen += [int(rng.choice(part)) for part in np.array_split(np.asarray(frames), take)]
    if len(chosen) < n:  # short episodes: the rest from the frames not chosen yet, spread over all
        taken = set(chosen) | exclude
        rest = [f for _, a, b in every for f in range(a, b) if f not in taken]
        chosen += [int(f) for f in rng.choice(rest, size=n - len(chosen), replace=False)]
    return sorted(chosen)


def frame_observation(dataset, index: int, contract: dict) -> dict:
    item = dataset[int(index)]
    obs = contract["observation"]
    keys = list(obs["images"]) + ([obs["state"]] if obs["state"] else [])
    return {**{k: item[k] for k in keys}, "task": item["task"], "episode_index": int(item["episode_index"])}


def frame_noise(contract: dict, seed: int, index: int) -> np.ndarray:
    """The start noise of dataset frame ``index`` (seeded by (seed, index)): the same whatever graphs run."""
    a = contract["action"]
    return np.random.default_rng([seed, int(index)]).standard_normal((a["chunk"], a["padded_dim"]), dtype=np.float32)


def dataset_action_chunks(dataset, frames: list[int], chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(the dataset's action chunks (F, chunk, dim) from each frame on, valid mask (F, chunk)): steps past
    the end of the frame's episode are masked."""
    table = dataset.hf_dataset.with_format("numpy")
    actions, episodes = np.stack(table["action"]).astype(np.float32), np.asarray(table["episode_index"])
    out = np.zeros((len(frames), chunk, actions.shape[-1]), dtype=np.float32)
    valid = np.zeros((len(frames), chunk), dtype=bool)
    for row, f in enumerate(frames):
        for k in range(chunk):
            j = f + k
            if j < len(actions) and episodes[j] == episodes[f]:
                out[row, k], valid[row, k] = actions[j], True
    return out, valid


# --- calibration buffers and the offline evaluation ---

def buffer_paths(output: str | os.PathLike, graphs) -> dict[str, Path]:
    """``-o buffer.npz`` -> {graph: buffer.<graph>.npz}; the provenance is buffer.json."""
    output = Path(output)
    stem = output.with_suffix("") if output.suffix == ".npz" else output
    return {g: stem.with_name(f"{stem.name}.{g}.npz") for g in graphs}


def provenance_path(output: str | os.PathLike) -> Path:
    output = Path(output)
    return (output.with_suffix("") if output.suffix == ".npz" else output).with_suffix(".json")


def record_buffers(export: str | os.PathLike, dataset_root: str | os.PathLike, frames: int, seed: int,
                   lerobot_dir=None, episodes: list[int] | None = None, threads: int = 2, progress: bool = True):
    """Run the float graphs on ``frames`` dataset frames (select_frames) and record every graph's feeds:
    the prefix's once a frame, the denoise step's at each step of the sampling loop (x_t, t and the
    prefix K/V as the float policy produces them), the chunk graph's (with the frame's noise) once a
    frame. Returns ({graph: arrays stacked on axis 0}, provenance)."""
    contract, _ = load_contract(export)
    dataset = open_dataset(dataset_root, contract)
    runner = LeRobotRunner(export, lerobot_dir=lerobot_dir, dataset_stats=dataset.meta.stats, threads=threads)
    chunk_runner = None
    if "chunk" in contract["graphs"]:
        chunk_runner = LeRobotRunner(export, {"chunk": runner.files["chunk"]}, lerobot_dir=lerobot_dir,
                                     dataset_stats=dataset.meta.stats, threads=threads)
    ranges = episode_ranges(dataset, episodes)
    chosen = select_frames(ranges, frames, seed)
    feeds: dict[str, list[dict]] = {g: [] for g in contract["graphs"]}

    def record(graph, feed):
        feeds[graph].append({k: np.array(v, copy=True) for k, v in feed.items()})

    for index in tqdm(chosen, desc="qvla-calib", unit="frame", disable=not progress):
        inputs = runner.observation_inputs(frame_observation(dataset, index, contract))
        noise = frame_noise(contract, seed, index)
        runner.sample(inputs, noise, record=record)
        if chunk_runner is not None:
            chunk_runner.sample(inputs, noise, record=record)
    arrays = {g: {k: np.concatenate([f[k] for f in fs], axis=0) for k in fs[0]} for g, fs in feeds.items() if fs}
    provenance = {
        "dataset": {"root": str(Path(dataset_root).resolve()), "repo_id": dataset.meta.repo_id,
                    "total_frames": int(dataset.meta.total_frames), "total_episodes": int(dataset.meta.total_episodes),
                    "episodes": episodes},
        "frames": chosen, "seed": seed,
        "noise": "frame_noise: default_rng([seed, frame]).standard_normal((chunk, padded_dim))",
        "policy": {**contract["policy"], "folder": str(runner.folder)},
        "graphs": {g: {"file": str(f), "sha256": file_sha256(f)} for g, f in runner.files.items() if g in arrays},
        "samples": {g: int(next(iter(a.values())).shape[0]) for g, a in arrays.items()},
        "normalization": "policy_preprocessor.json" if (runner.folder / "policy_preprocessor.json").is_file()
                         else "the dataset's meta/stats.json",
    }
    return arrays, provenance


def calibration_frames(path: str | os.PathLike) -> list[int]:
    """The frames a qvla-calib provenance JSON (buffer.json) lists."""
    try:
        return [int(f) for f in json.loads(Path(path).read_text())["frames"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise QvlaInputError(f"--calib-json {path}: not a qvla-calib provenance file ({type(exc).__name__}: {exc})") from None


def evaluate_frames(export, dataset_root, compiled: dict[str, str], frames: int, seed: int, exclude=(),
                    lerobot_dir=None, episodes=None, threads: int = 2, progress: bool = True) -> dict:
    """FP32 (the exported graphs) vs ``compiled`` (graph -> file) on held-out dataset frames, same
    observations and noise: the action error in the dataset's units, and each against the dataset's
    own action chunk."""
    contract, base = load_contract(export)
    dataset = open_dataset(dataset_root, contract)
    stats = dataset.meta.stats
    # the float reference of a compiled chunk graph is the exported chunk graph, else prefix + denoise
    chunk = {"chunk": base / contract["graphs"]["chunk"]["file"]} if "chunk" in compiled else None
    reference = LeRobotRunner(export, chunk, lerobot_dir=lerobot_dir, dataset_stats=stats, threads=threads)
    policy = LeRobotRunner(export, compiled, lerobot_dir=lerobot_dir, dataset_stats=stats, threads=threads)
    chosen = select_frames(episode_ranges(dataset, episodes), frames, seed, exclude)
    ref_actions, actions = [], []
    for index in tqdm(chosen, desc="qvla-eval", unit="frame", disable=not progress):
        inputs = reference.observation_inputs(frame_observation(dataset, index, contract))
        noise = frame_noise(contract, seed, index)
        ref_actions.append(reference.postprocess(reference.sample(inputs, noise)))
        actions.append(policy.postprocess(policy.sample(inputs, noise)))
    ref, got = np.stack(ref_actions), np.stack(actions)
    truth, valid = dataset_action_chunks(dataset, chosen, ref.shape[1])
    err = np.abs(got - ref)
    scale = float(np.std(ref)) or 1.0

    def vs_truth(a):
        e = np.abs(a - truth)[valid]
        return {"mean_abs": float(e.mean()), "rms": float(np.sqrt(np.mean(e ** 2)))}

    return {
        "frames": chosen, "excluded_frames": len(set(exclude)), "seed": seed,
        "graphs": {g: str(f) for g, f in policy.graph_files.items()},
        "reference_graphs": {g: str(f) for g, f in reference.graph_files.items()},
        "action_error": {"mean_abs": float(err.mean()), "max_abs": float(err.max()),
                         "rms": float(np.sqrt(np.mean(err ** 2))), "relative": float(err.mean()) / scale,
                         "mean_abs_per_dim": err.reshape(-1, err.shape[-1]).mean(axis=0).tolist()},
        "vs_dataset": {"fp32": vs_truth(ref), "compiled": vs_truth(got), "steps": int(valid.sum())},
        "latency_ms": {"fp32": 1e3 * float(np.mean(reference.latencies)), "compiled": 1e3 * float(np.mean(policy.latencies))},
    }
