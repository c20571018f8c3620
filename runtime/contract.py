"""The ONNX policy I/O contract every qvla policy follows (the runtime runs it, models/ exports it).

Inputs (batch axis 0 dynamic): ``image`` float32 (B,3,64,64) in [0,1], ``tokens`` int64 (B,T)
word ids of the policy's tokenizer (runtime/vocab.txt unless the model carries its own, pad 0), ``state`` float32 (B,STATE_DIM),
``noise`` float32 (B,H,4) (and ``wrist`` float32 (B,3,64,64) if the model uses the wrist view);
output ``actions`` float32 (B,H,4) in env units. ``policy_inputs`` builds everything except
``noise``. The bundled model (models/vla.py) takes its defaults for H, T and the wrist view from
here.
"""

from __future__ import annotations

import numpy as np

from .tokenizer import Tokenizer, default_tokenizer

CHUNK = 8  # H: actions predicted per call
EXECUTE = 4  # actions of each chunk executed before re-planning
MAX_TOKENS = 20  # T: words per instruction (longer ones are truncated, shorter ones padded)
USE_WRIST = False  # whether the bundled policy takes the wrist view
ACTION_DIM = 4
REQUIRED_INPUTS = ("image", "tokens", "state", "noise")
OPTIONAL_INPUTS = ("wrist",)
OUTPUT = "actions"


def image_to_input(image: np.ndarray) -> np.ndarray:
    """(64,64,3) uint8 HWC -> (1,3,64,64) float32 in [0, 1]."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got shape {image.shape}")
    return (image.astype(np.float32) / 255.0).transpose(2, 0, 1)[None].copy()


def policy_inputs(obs: dict, instruction: str, max_tokens: int = MAX_TOKENS,
                  use_wrist: bool = USE_WRIST, tokenizer: Tokenizer | None = None) -> dict[str, np.ndarray]:
    """Every ONNX input except ``noise``, batch 1, from an env observation and its instruction
    (``tokenizer``: the policy's own vocabulary, default runtime/vocab.txt)."""
    for key in ("image", "state") + (("wrist",) if use_wrist else ()):
        if key not in obs:
            raise ValueError(f"observation has no {key!r} entry (keys: {sorted(obs)})")
    inputs = {
        "image": image_to_input(obs["image"]),
        "tokens": (tokenizer or default_tokenizer()).encode(instruction, max_tokens)[None],
        "state": np.asarray(obs["state"], dtype=np.float32).reshape(1, -1),
    }
    if use_wrist:
        inputs["wrist"] = image_to_input(obs["wrist"])
    return inputs


__all__ = ["CHUNK", "EXECUTE", "MAX_TOKENS", "USE_WRIST", "ACTION_DIM", "REQUIRED_INPUTS", "OPTIONAL_INPUTS",
           "OUTPUT", "image_to_input", "policy_inputs"]
