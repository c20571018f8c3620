"""DuQuant-style reparameterization before rounding: smoothing, then per-head rotation.

Both are exact in floating point and fold into constants (passes/smooth_linear_inputs.py,
passes/rotate_head_channels.py). Their statistics (per-channel max|X| of each smoothed input, and
the head size of each rotated attention, read from the shape of V split into heads) come from one
ORT pass over the calibration buffer. The returned `transforms` say, for each quantized linear,
what it got and why not the rest.
"""

from __future__ import annotations

import math

import numpy as np
import onnx_ir as ir

from qvla_compiler.calib_buffer import CalibrationBuffer
from qvla_compiler.config import QuantConfig
from qvla_compiler.passes.find_layer_roles import LinearLayer
from qvla_compiler.passes.rotate_head_channels import HeadRotation, RotateHeadChannelsPass
from qvla_compiler.passes.smooth_linear_inputs import SmoothLinearInputsPass, input_groups
from qvla_compiler.probes import run_with_probes
from qvla_compiler.producers import find_producer

_NO_ROTATION = "no foldable rotation: only an O projection's input (via V) is rotated; residual-stream rotation is not implemented"


def reparameterize(model: ir.Model, layers: list[LinearLayer], selected: list[LinearLayer],
                   buffer: CalibrationBuffer | None, config: QuantConfig) -> dict[str, dict]:
    transforms = {l.name: {"smoothed": False, "rotated": False} for l in selected}
    if buffer is None or (config.smooth <= 0 and not config.rotate):
        return transforms
    groups, skipped = input_groups(selected, layers) if config.smooth > 0 else ([], {})
    for name, why in skipped.items():
        transforms[name]["smooth_skipped"] = why
    by_output = {(l.bias_add or l.node).outputs[0].name: l for l in layers}
    candidates = []
    if config.rotate:
        for o in (l for l in selected if l.role == "o"):
            p = find_producer(o.node.inputs[0], o.in_features, by_output)
            if p.through_attention:
                candidates.append((o, p.linear, p.heads_value.name))
    absmax = {g.x.name: np.zeros(g.linears[0].in_features) for g in groups}
    head_dim = {}

    def observe(values):
        for name, v in values.items():
            if name in absmax:
                absmax[name] = np.maximum(absmax[name], np.abs(v).reshape(-1, v.shape[-1]).max(axis=0))
            head_dim[name] = v.shape[-1]

    probes = [*absmax, *(c[2] for c in candidates)]
    if probes:
        run_with_probes(model, probes, buffer, config.calib_batch, observe)
    if groups:
        smoothing = SmoothLinearInputsPass(groups, absmax, config.smooth)
        smoothing(model)
        for g in groups:
            for l in g.linears:
                transforms[l.name].update(smoothed=True, smooth_into=g.producer.reason)
    # Steps that share V's and O's weights share one rotation: fold it once per weight.
    unique = {(v.weight.name, o.weight.name): (o, v, hv) for o, v, hv in candidates}
    rotations = [HeadRotation(v, o, math.gcd(config.rotate_block, head_dim[hv])) for o, v, hv in unique.values()]
    RotateHeadChannelsPass(rotations)(model)
    for rot in rotations:
        for o, v, _ in candidates:
            if (v.weight.name, o.weight.name) == (rot.v.weight.name, rot.o.weight.name):
                transforms[o.name].update(rotated=True, rotate_block=rot.block, rotate_into=v.name)
    if config.rotate:
        for name, t in transforms.items():
            if not t["rotated"]:
                t["rotate_skipped"] = _NO_ROTATION
    return transforms
