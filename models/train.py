"""Train the bundled VLA policy by flow matching on expert demonstrations (CPU, resumable).

Loss, with a = the normalised expert chunk (H, 4), e ~ N(0, I), t = 0.999 (1 - u), u ~ Beta(1.5, 1)
(more weight on noisy times, as in GR00T) and m the chunk's valid-step mask:
    x_t = (1 - t) e + t a,   L = sum m * || v_theta(x_t, t | obs) - (a - e) ||^2 / sum m
The backbone runs once per sample and the DiT ``--flow-samples`` times (different t and e), which
trains the action head more per backbone pass. AdamW, linear warm-up + cosine decay, bf16 autocast
(only where the CPU has native bf16: AMX or AVX512-BF16), an EMA of the weights is what gets exported.

Every ``--save-every`` steps the run writes ``<run>/last.pt`` (model, EMA, optimiser, step, RNG) and
``<run>/policy.pt`` (EMA weights in the bundled-checkpoint format); restarting the same command
resumes from ``last.pt``.

    nohup qvla-train --data data/demos --run runs/vla --steps 8000 > runs/vla.out 2>&1 &
"""

from __future__ import annotations

import argparse
import copy
import glob
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from qvla_compiler.core.atomic import atomic_path
from qvla_compiler.runtime.tokenizer import Tokenizer, default_tokenizer, knows_all_words

from .vla import VLA, VLAConfig, save_checkpoint


class DemoDataset:
    """All demonstration steps in memory, with chunk labels built on the fly."""

    def __init__(self, files: list[str], horizon: int, max_tokens: int, use_wrist: bool = False,
                 tokenizer: Tokenizer | None = None):
        if not files:
            raise ValueError("no demonstration files found")
        tok = tokenizer or default_tokenizer()
        parts = {k: [] for k in ("image", "wrist", "state", "action", "trainable", "episode", "step", "goal_pos")}
        tokens_per_ep: list[np.ndarray] = []
        ep_offset = 0
        for f in sorted(files):
            with np.load(f) as d:
                keys = ["image", "state", "action", "trainable", "episode", "step"] + (["wrist"] if use_wrist else [])
                keys += ["goal_pos"] if "goal_pos" in d.files else []
                for k in keys:
                    parts[k].append(d[k])
                parts["episode"][-1] = parts["episode"][-1].astype(np.int64) + ep_offset
                tokens_per_ep += [tok.encode(str(s), max_tokens) for s in d["instructions"]]
                ep_offset += len(d["instructions"])
        self.image = np.concatenate(parts["image"])
        self.wrist = np.concatenate(parts["wrist"]) if use_wrist else None
        self.state = np.concatenate(parts["state"]).astype(np.float32)
        self.action = np.concatenate(parts["action"]).astype(np.float32)
        self.trainable = np.concatenate(parts["trainable"]).astype(bool)
        self.episode = np.concatenate(parts["episode"])
        self.ep_tokens = np.stack(tokens_per_ep)
        has_goal = len(parts["goal_pos"]) == len(parts["action"])
        self.goal_pos = np.concatenate(parts["goal_pos"]).astype(np.float32) if has_goal else None
        self.horizon = horizon
        n = len(self.action)
        # chunk[i, j] = i + j if that step is in the same episode, else the episode's last step
        idx = np.arange(n)[:, None] + np.arange(horizon)[None]
        same = (idx < n) & (self.episode[np.minimum(idx, n - 1)] == self.episode[:, None])
        last = np.zeros(n, dtype=np.int64)
        ends = np.r_[np.nonzero(np.diff(self.episode))[0], n - 1]
        starts = np.r_[0, ends[:-1] + 1]
        for s, e in zip(starts, ends):
            last[s:e + 1] = e
        self.chunk_idx = np.where(same, idx, last[:, None])
        self.chunk_mask = (same & self.trainable[np.minimum(idx, n - 1)]).astype(np.float32)
        self.sample_idx = np.nonzero(self.trainable)[0]

    def __len__(self) -> int:
        return len(self.sample_idx)

    @property
    def num_episodes(self) -> int:
        return len(self.ep_tokens)

    def stats(self) -> dict[str, np.ndarray]:
        a = self.action[self.trainable]
        return {"state_mean": self.state.mean(0), "state_std": np.maximum(self.state.std(0), 1e-2),
                "action_mean": a.mean(0), "action_std": np.maximum(a.std(0), 1e-2)}

    def batch(self, rng: np.random.Generator, size: int, shift: int = 0) -> dict[str, torch.Tensor]:
        i = self.sample_idx[rng.integers(0, len(self.sample_idx), size)]
        out = {
            "image": _augment(self.image[i], rng, shift),
            "tokens": torch.from_numpy(self.ep_tokens[self.episode[i]]),
            "state": torch.from_numpy(self.state[i]),
            "actions": torch.from_numpy(self.action[self.chunk_idx[i]]),
            "mask": torch.from_numpy(self.chunk_mask[i]),
        }
        if self.wrist is not None:
            out["wrist"] = _augment(self.wrist[i], rng, shift)
        if self.goal_pos is not None:
            out["goal_pos"] = torch.from_numpy(self.goal_pos[i])
        return out


def _augment(images: np.ndarray, rng: np.random.Generator, shift: int) -> torch.Tensor:
    """uint8 (B,H,W,3) -> float (B,3,H,W) in [0,1], randomly shifted by up to ``shift`` pixels."""
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)
    if shift <= 0:
        return x.contiguous()
    b, _, h, w = x.shape
    padded = torch.nn.functional.pad(x, (shift,) * 4, mode="replicate")
    dx, dy = rng.integers(0, 2 * shift + 1, (2, b))
    return torch.stack([padded[k, :, dy[k]:dy[k] + h, dx[k]:dx[k] + w] for k in range(b)])


class GoalHead(torch.nn.Module):
    """Auxiliary training-only readout: the current sub-goal's cube and destination positions
    (privileged, from the simulator) regressed from the backbone's state-token feature. It gives
    the vision/language grounding a dense signal; it is not part of the policy or its export."""

    def __init__(self, dim: int, mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(dim, dim), torch.nn.GELU(), torch.nn.Linear(dim, len(mean)))
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def loss(self, context: torch.Tensor, goal_pos: torch.Tensor) -> torch.Tensor:
        pred = self.net(context[:, -1]).float()
        return ((pred - (goal_pos - self.mean) / self.std) ** 2).mean()


def flow_matching_loss(model: VLA, batch: dict, flow_samples: int, gen: torch.Generator,
                       goal_head: GoalHead | None = None, aux_weight: float = 0.0) -> torch.Tensor:
    context = model.encode(batch["image"], batch["tokens"], batch["state"], batch.get("wrist"))
    aux = goal_head.loss(context, batch["goal_pos"]) if goal_head is not None and aux_weight > 0 else None
    a = model.normalize_actions(batch["actions"])
    mask = batch["mask"]
    if flow_samples > 1:  # the DiT's cross-attention repeats its K/V over the flow samples
        a = a.repeat_interleave(flow_samples, 0)
        mask = mask.repeat_interleave(flow_samples, 0)
    n = a.shape[0]
    noise = torch.randn(a.shape, generator=gen)
    u = torch.distributions.Beta(1.5, 1.0).sample((n,))
    t = 0.999 * (1.0 - u)
    tt = t[:, None, None]
    x_t = (1.0 - tt) * noise + tt * a
    v = model.velocity(x_t, t, context).float()
    err = ((v - (a - noise)) ** 2).mean(-1)
    loss = (err * mask).sum() / mask.sum().clamp_min(1.0)
    return loss if aux is None else loss + aux_weight * aux


def lr_at(step: int, total: int, peak: float, warmup: int, floor: float = 0.05) -> float:
    if step < warmup:
        return peak * (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return peak * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def _param_groups(model: torch.nn.Module, weight_decay: float):
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (decay if p.ndim >= 2 and "embed" not in name else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def with_added_view(weights: dict, src: VLAConfig, dst: VLAConfig) -> dict:
    """Warm start across an added camera: a policy trained on the front view alone, continued with
    the wrist view too, gets the backbone's position embedding of the longer prefix
    [front patches, wrist patches, words, state] with the wrist rows copied from the front ones
    (the same patch grid; a little noise, the embedding's init scale, tells the views apart).
    Everything else is the same shape in both and loads as it is."""
    key = "llm.pos_embed"
    if src.use_wrist or not dst.use_wrist or key not in weights or src.num_patches != dst.num_patches:
        return weights
    old, n = weights[key], src.num_patches
    wrist = old[:, :n] + torch.randn_like(old[:, :n]) * 0.02
    return {**weights, key: torch.cat([old[:, :n], wrist, old[:, n:]], dim=1)}


def demo_instructions(files: list[str]) -> list[str]:
    out: list[str] = []
    for f in files:
        with np.load(f) as d:
            out += [str(s) for s in d["instructions"]]
    return out


def vocabulary_for(instructions: list[str]) -> tuple[str, ...]:
    """() when runtime/vocab.txt knows every word of the demonstrations (the bundled policy's
    tabletop instructions), else a vocabulary of their own words (e.g. Meta-World's MT10)."""
    if knows_all_words(default_tokenizer(), instructions):
        return ()
    return tuple(Tokenizer.build(instructions).vocab)


def build_config(args, vocab: tuple[str, ...] = ()) -> VLAConfig:
    overrides = json.loads(args.config) if args.config else {}
    size = len(vocab) if vocab else len(default_tokenizer())
    return VLAConfig(vocab_size=size, vocab=vocab, use_wrist=args.wrist, **overrides)


def native_bf16() -> bool:
    """Whether this CPU has bf16 matrix instructions (AMX tiles or AVX512-BF16)."""
    cpu = torch.cpu
    return any(getattr(cpu, f, lambda: False)() for f in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"))


def train(args) -> Path:
    torch.set_num_threads(args.threads)
    if args.bf16 is None:
        args.bf16 = native_bf16()
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    log = open(run / "train.log", "a", buffering=1)

    def say(msg: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        print(line, flush=True)
        log.write(line + "\n")

    files = sorted(f for folder in args.data for f in glob.glob(os.path.join(folder, "*.npz")))
    last_path = run / "last.pt"
    resume = torch.load(last_path, weights_only=False) if last_path.exists() else None
    if resume:
        cfg = VLAConfig.from_dict(resume["config"])
    else:
        cfg = build_config(args, vocabulary_for(demo_instructions(files)) if files else ())
    t0 = time.time()
    data = DemoDataset(files, cfg.horizon, cfg.max_tokens, cfg.use_wrist, cfg.tokenizer)
    say(f"data: {len(files)} files, {data.num_episodes} episodes, {len(data.action)} steps, "
        f"{len(data)} trainable ({time.time() - t0:.0f} s to load)")

    torch.manual_seed(args.seed)  # the initial weights (a resumed run then restores its RNG state)
    model = VLA(cfg)
    ema = copy.deepcopy(model).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    goal_head = None
    if data.goal_pos is not None and args.aux_weight > 0:
        goal_head = GoalHead(cfg.llm_dim, data.goal_pos.mean(0), np.maximum(data.goal_pos.std(0), 1e-3))
    params = torch.nn.ModuleList([model] + ([goal_head] if goal_head is not None else []))
    opt = torch.optim.AdamW(_param_groups(params, args.weight_decay), lr=args.lr, betas=(0.9, 0.95))
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    step, elapsed = 0, 0.0  # elapsed: training wall seconds summed over every resume of the run
    if resume:
        model.load_state_dict(resume["model"])
        ema.load_state_dict(resume["ema"])
        if goal_head is not None and resume.get("goal_head"):
            goal_head.load_state_dict(resume["goal_head"])
        opt.load_state_dict(resume["optimizer"])
        step = resume["step"]
        elapsed = resume.get("elapsed", 0.0)
        rng.bit_generator.state = resume["np_rng"]
        gen.set_state(resume["torch_rng"])
        torch.set_rng_state(resume["torch_global_rng"])
        say(f"resumed from {last_path} at step {step}")
    else:
        stats = data.stats()
        for m in (model, ema):
            m.set_normalization(**stats)
        if args.init:
            # Warm start: weights (the EMA if present) of another run; buffers stay this run's.
            src = torch.load(args.init, weights_only=False)
            weights = src.get("ema") or src.get("state_dict") or src["model"]
            if "config" in src:
                weights = with_added_view(weights, VLAConfig.from_dict(src["config"]), cfg)
            own = model.state_dict()
            weights = {k: v for k, v in weights.items() if k in own and own[k].shape == v.shape
                       and not k.startswith(("state_", "action_"))}
            model.load_state_dict(weights, strict=False)
            say(f"initialised {len(weights)}/{len(own)} tensors from {args.init}")
        ema.load_state_dict(model.state_dict())
        say(f"config: {json.dumps(cfg.to_dict())}")
        say(f"params: {model.num_parameters() / 1e6:.3f}M; total steps {args.steps}, batch {args.batch}, "
            f"{'bf16 autocast' if args.bf16 else 'float32'}")

    def save() -> None:
        # policy.pt first: a run killed between the two writes then redoes this save on resume,
        # while last.pt at the final step with an older policy.pt would never be repaired
        save_checkpoint(run / "policy.pt", ema, step=step)
        with atomic_path(last_path, suffix=".pt") as tmp:
            torch.save({"config": cfg.to_dict(), "model": model.state_dict(), "ema": ema.state_dict(),
                        "optimizer": opt.state_dict(), "step": step, "elapsed": elapsed,
                        "goal_head": goal_head.state_dict() if goal_head is not None else None,
                        "np_rng": rng.bit_generator.state, "torch_rng": gen.get_state(),
                        "torch_global_rng": torch.get_rng_state(), "args": vars(args)}, tmp)
        if args.keep_every and step % args.keep_every == 0:
            save_checkpoint(run / f"policy_{step:06d}.pt", ema, step=step)

    model.train()
    t_last, loss_acc, n_acc = time.time(), 0.0, 0
    t_seg = time.time()
    while step < args.steps:
        lr = lr_at(step, args.steps, args.lr, args.warmup)
        for g in opt.param_groups:
            g["lr"] = lr
        batch = data.batch(rng, args.batch, args.shift)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            loss = flow_matching_loss(model, batch, args.flow_samples, gen, goal_head, args.aux_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params.parameters(), 1.0)
        opt.step()
        with torch.no_grad():
            decay = min(args.ema, (1 + step) / (10 + step))
            for pe, pm in zip(ema.parameters(), model.parameters()):
                pe.lerp_(pm, 1.0 - decay)
        step += 1
        loss_acc += loss.detach().item()
        n_acc += 1
        if step % args.log_every == 0 or step == args.steps:
            dt = time.time() - t_last
            say(f"step {step} loss {loss_acc / n_acc:.4f} lr {lr:.2e} "
                f"{n_acc * args.batch / dt:.1f} samples/s")
            t_last, loss_acc, n_acc = time.time(), 0.0, 0
        if step % args.save_every == 0 or step == args.steps:
            elapsed, t_seg = elapsed + time.time() - t_seg, time.time()
            save()
    say(f"done at step {step} ({elapsed / 3600:.2f} h of training over all resumes)")
    log.close()
    return run / "policy.pt"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qvla-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", default=["data/demos"],
                   help="folder(s) of demonstration .npz files, models/demos.py (default: data/demos)")
    p.add_argument("--run", default="runs/vla",
                   help="run folder (logs, last.pt, policy.pt); resumed if present (default: %(default)s)")
    p.add_argument("--steps", type=int, default=8000, help="optimiser steps in all (default: %(default)s)")
    p.add_argument("--batch", type=int, default=64, help="samples per step (default: %(default)s)")
    p.add_argument("--flow-samples", type=int, default=4,
                   help="DiT passes (t, noise) per backbone pass (default: %(default)s)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak AdamW learning rate (default: %(default)s)")
    p.add_argument("--warmup", type=int, default=300,
                   help="linear warm-up steps before the cosine decay (default: %(default)s)")
    p.add_argument("--weight-decay", type=float, default=0.01, help="AdamW weight decay (default: %(default)s)")
    p.add_argument("--ema", type=float, default=0.999,
                   help="decay of the weights' EMA, what policy.pt holds (default: %(default)s)")
    p.add_argument("--shift", type=int, default=0,
                   help="random image shift augmentation in pixels; 0: off (default: %(default)s)")
    p.add_argument("--aux-weight", type=float, default=1.0,
                   help="weight of the auxiliary goal-position loss (needs goal_pos in the demos; 0: off) "
                        "(default: %(default)s)")
    p.add_argument("--wrist", action="store_true", help="also feed the wrist camera")
    p.add_argument("--init", default="",
                   help="warm-start weights from this checkpoint, new runs only (default: none, from scratch)")
    p.add_argument("--config", default="", help="JSON overrides of VLAConfig fields (default: none)")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default: %(default)s)")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                   help="bf16 autocast (default: only on a CPU with native bf16, AMX or AVX512-BF16; "
                        "emulated bf16 is ~3x slower than float32)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights and batches (default: %(default)s)")
    p.add_argument("--log-every", type=int, default=25, help="steps between log lines (default: %(default)s)")
    p.add_argument("--save-every", type=int, default=200,
                   help="steps between saves of last.pt and policy.pt (default: %(default)s)")
    p.add_argument("--keep-every", type=int, default=1000,
                   help="also keep policy_<step>.pt every this many steps; 0: never (default: %(default)s)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    missing = [d for d in args.data if not os.path.isdir(d)]
    if missing:
        print(f"qvla-train: demonstration folder not found: {missing[0]}", file=sys.stderr)
        return 2
    try:
        train(args)
    except ValueError as e:
        print(f"qvla-train: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
