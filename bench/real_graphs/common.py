"""What the policy builders share: how big a policy is built (Scale), and small build helpers."""

from __future__ import annotations

import dataclasses

from qvla_compiler.runtime.lerobot_env import patched  # noqa: F401  (the policy builders' helper)


@dataclasses.dataclass(frozen=True)
class Scale:
    """How big a policy is built. None = the policy's default. Widths, heads, KV heads and head
    dims always stay at the default: they are what makes the graphs real."""

    llm_layers: int | None = 2
    expert_layers: int | None = 2
    vision_layers: int | None = 1
    vocab: int = 1024
    image_size: int | None = 112
    cameras: int = 1
    lang_tokens: int = 8
    chunk: int | None = None
    steps: int | None = 2
    batch: int = 1

    full_size: bool = False  # the denoise graph at the policy's default size

    @property
    def label(self) -> str:
        return "full" if self.full_size else "reduced"


REDUCED = Scale()
# Default config throughout except the vocabulary (not in the denoise graph) and the vision/LLM
# depth, which the denoise graph does not contain either (their K/V or features are its inputs).
FULL = Scale(llm_layers=1, expert_layers=None, vision_layers=1, vocab=1024, image_size=None, cameras=2,
             lang_tokens=16, chunk=None, steps=None, full_size=True)
# Only the denoise graph is built at FULL: its backbone enters as inputs, so the backbone's own
# depth (kept at 1 here) does not change the graph; the full loop is exported at REDUCED.



def randomize_norms(model, seed: int = 0, std: float = 0.1):
    """Random init leaves every norm's affine weight at its constant default (ones, or zeros for
    Gemma's 1 + w), so all norms of a graph hold one identical tensor, which dedup merges into a
    single shared initializer: nothing a trained policy has, and it stops smoothing from folding
    into them. Each norm parameter gets N(0, std) added."""
    import torch  # optional: torch (the lerobot extra)

    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if "norm" not in type(module).__name__.lower():
                continue
            for param in module.parameters(recurse=False):
                param.add_(torch.randn(param.shape, generator=gen) * std)
    return model
