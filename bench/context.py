"""What every stage shares: the options, the paths under --build and --out, and provenance."""

from __future__ import annotations

import subprocess
from pathlib import Path

from bench.configs import CONFIGS, Config
from bench.resume import REPO, read_json


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "qvla_compiler", "passes", "runtime", "models"],
                               cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def checkpoint_step(path) -> int | None:
    """The training step a qvla checkpoint was saved at (its ``step`` entry), if recorded."""
    import torch  # optional: torch (the sim extra), read only for provenance

    try:
        step = torch.load(path, map_location="cpu", weights_only=False).get("step")
        return int(step) if step is not None else None
    except Exception:  # provenance only: never fail the benchmark over it
        return None


def rel(path) -> str:
    """A path as written in commands: relative to the repo when inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def default_checkpoint(benchmark: str = "tabletop") -> str:
    """The bundled policy of a benchmark (tabletop: else a local training run's)."""
    from qvla_compiler.models.export import DEFAULT_CHECKPOINT, MT10_CHECKPOINT  # optional: torch, which export imports

    if benchmark == "mt10":
        return str(MT10_CHECKPOINT)
    return str(DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.exists() else REPO / "runs" / "vla" / "policy.pt")


class Bench:
    """Paths and options shared by the stages."""

    def __init__(self, args):
        self.args = args
        self.out = Path(args.out)
        self.build = Path(args.build)
        self.out.mkdir(parents=True, exist_ok=True)
        self.build.mkdir(parents=True, exist_ok=True)
        self.configs = [CONFIGS[n] for n in args.configs]
        self.revision = git_revision()

    def fp32_path(self, steps: int | None) -> Path:
        return self.build / ("fp32.onnx" if steps is None else f"fp32.s{steps}.onnx")

    def model_path(self, config: Config) -> Path:
        return self.fp32_path(config.steps) if config.kind == "fp32" else self.build / f"{config.name}.onnx"

    @property
    def calib_path(self) -> Path:
        return self.build / "calib.npz"

    def reference_of(self, config: Config) -> Path | None:
        """The float model a config's actions are compared against: FP32 with the same steps."""
        if config.kind == "fp32":
            return None if config.steps is None else self.fp32_path(None)
        return self.fp32_path(config.steps)

    def built(self, config: Config) -> bool:
        """The config's model exists (and for a compiled one, its compile succeeded)."""
        if config.kind == "fp32":
            return self.model_path(config).exists()
        prev = read_json(self.out / "compile" / f"{config.name}.json")
        return bool(prev and prev.get("ok")) and self.model_path(config).exists()
