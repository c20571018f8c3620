"""Quick closed-loop check of a PyTorch checkpoint in the tabletop envs (no ONNX needed).

The policy predicts a chunk of H actions from N(0, I) start noise and the env executes the first
EXECUTE of them before re-planning. Episodes use seed + i (evaluation seeds, disjoint from the
training seeds >= 1_000_000). The official evaluation of exported models is runtime/evaluate.py.

    python -m qvla_compiler.models.rollout --checkpoint runs/vla/policy.pt --episodes 20
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from qvla_compiler.runtime.contract import EXECUTE, policy_inputs
from qvla_compiler.runtime.envs import SUITES, make_env

from .vla import VLA, load_checkpoint


class TorchPolicy:
    """Callable obs, instruction -> next action, re-planning every ``execute`` steps."""

    def __init__(self, model: VLA, execute: int = EXECUTE, steps: int | None = None, seed: int = 0):
        self.model = model.eval()
        self.execute = execute
        self.steps = steps
        self.rng = np.random.default_rng(seed)
        self.queue: list[np.ndarray] = []

    def reset(self) -> None:
        self.queue = []

    @torch.no_grad()
    def chunk(self, obs: dict, instruction: str) -> np.ndarray:
        cfg = self.model.cfg
        x = {k: torch.from_numpy(v) for k, v in
             policy_inputs(obs, instruction, cfg.max_tokens, cfg.use_wrist, cfg.tokenizer).items()}
        noise = torch.from_numpy(self.rng.standard_normal((1, cfg.horizon, cfg.action_dim)).astype(np.float32))
        return self.model.sample(x["image"], x["tokens"], x["state"], noise, steps=self.steps,
                                 wrist=x.get("wrist"))[0].numpy()

    def __call__(self, obs: dict, instruction: str) -> np.ndarray:
        if not self.queue:
            self.queue = list(self.chunk(obs, instruction)[: self.execute])
        return self.queue.pop(0)


def run_suite(policy: TorchPolicy, suite: str, episodes: int, seed: int = 0) -> dict:
    env = make_env(suite)
    successes, lengths = [], []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        policy.reset()
        done = False
        steps = 0
        while not done:
            obs, _, terminated, truncated, info = env.step(policy(obs, info["instruction"]))
            done = terminated or truncated
            steps += 1
        successes.append(bool(info["is_success"]))
        lengths.append(steps)
    env.close()
    return {"suite": suite, "episodes": episodes, "success": float(np.mean(successes)),
            "mean_length": float(np.mean(lengths))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Closed-loop success of a PyTorch VLA checkpoint.")
    p.add_argument("--checkpoint", default="runs/vla/policy.pt")
    p.add_argument("--suites", nargs="+", default=list(SUITES), choices=list(SUITES))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="Euler steps (default: the model's)")
    p.add_argument("--execute", type=int, default=EXECUTE)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint)
    policy = TorchPolicy(model, args.execute, args.steps, seed=args.seed)
    results = []
    for suite in args.suites:
        t0 = time.time()
        r = run_suite(policy, suite, args.episodes, args.seed)
        r["seconds"] = round(time.time() - t0, 1)
        results.append(r)
        print(json.dumps(r), flush=True)
    print(json.dumps({"average_success": float(np.mean([r["success"] for r in results]))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
