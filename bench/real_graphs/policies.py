"""The four policies: how to build each and its two graphs."""

from __future__ import annotations

import dataclasses

from bench.real_graphs.common import FULL, REDUCED, Scale
from bench.real_graphs.groot import (GrootDenoiseStep, GrootSampleLoop, build_groot, groot_denoise_inputs,
                                     groot_loop_inputs)
from bench.real_graphs.inventory import EXPECTED
from qvla_compiler.models.lerobot_pi_graphs import PiGraphs
from bench.real_graphs.pi import build_pi, pi_denoise_inputs, pi_loop_inputs
from bench.real_graphs.smolvla import (SmolDenoiseStep, SmolSampleLoop, build_smolvla, smol_denoise_inputs,
                                       smol_loop_inputs)


@dataclasses.dataclass(frozen=True)
class Policy:
    """How to build one policy and its two graphs. `graphs[name](model, scale)` returns
    (nn.Module, inputs(batch, seed) -> dict of numpy arrays)."""

    name: str
    build: object
    graphs: dict
    expected: object
    reduced: Scale = REDUCED
    full: Scale = FULL


def _pi_policy(kind: str) -> Policy:
    return Policy(
        kind,
        build=lambda scale: build_pi(kind, scale),
        graphs={
            "denoise": lambda m, s: (PiGraphs(m, kind).denoise_module(), lambda b, seed: pi_denoise_inputs(m, kind, s, b, seed)),
            "loop": lambda m, s: (PiGraphs(m, kind, s.cameras).chunk_module(),
                                  lambda b, seed: pi_loop_inputs(m, kind, s, b, seed)),
        },
        expected=EXPECTED[kind],
    )


POLICIES = {
    "pi0": _pi_policy("pi0"),
    "pi05": _pi_policy("pi05"),
    "smolvla": Policy(
        "smolvla",
        build=build_smolvla,
        graphs={
            "denoise": lambda m, s: (SmolDenoiseStep.make(m), lambda b, seed: smol_denoise_inputs(m, s, b, seed)),
            "loop": lambda m, s: (SmolSampleLoop.make(m, s.cameras), lambda b, seed: smol_loop_inputs(m, s, b, seed)),
        },
        expected=EXPECTED["smolvla"],
        # SigLIP patch 16 and a pixel shuffle by 4: the image side must be a multiple of 64
        reduced=dataclasses.replace(REDUCED, image_size=256),
        # the expert has one layer per VLM layer (16) and reads each one's K/V: the VLM's depth is
        # the expert's, so it stays at the default
        full=dataclasses.replace(FULL, llm_layers=None),
    ),
    "groot": Policy(
        "groot",
        build=build_groot,
        graphs={
            "denoise": lambda m, s: (GrootDenoiseStep.make(m), lambda b, seed: groot_denoise_inputs(m, s, b, seed)),
            "loop": lambda m, s: (GrootSampleLoop.make(m), lambda b, seed: groot_loop_inputs(m, s, b, seed)),
        },
        expected=EXPECTED["groot"],
        full=dataclasses.replace(FULL, llm_layers=1, cameras=1),
    ),
}
