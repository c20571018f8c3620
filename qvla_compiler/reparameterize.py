"""DuQuant-style reparameterization before rounding: residual rotation, smoothing, head rotation.

All are exact in floating point and fold into constants (passes/rotate_residual_stream.py,
passes/smooth_linear_inputs.py, passes/rotate_head_channels.py). The residual rotation is checked
in ORT on a few buffer samples and undone if the outputs move (a stream that is not purely
RMS-normed). Their statistics (per-channel max|X| of each smoothed input per fold of the buffer
and a bounded sample of its rows, for the held-out choices of the smoothing strength and of each
head rotation, qvla_compiler/smoothing_choice.py; the head size of each rotated attention, read
from the shape of V split into heads) come from one ORT pass over the calibration buffer, on the
model before smoothing: every choice is made on original weights and statistics, and only then
are the smoothing and rotation passes applied (in that order: a rotation acts on smoothed X).
The returned `transforms` say, for each quantized linear, what it got and why not the rest.
"""

from __future__ import annotations

import math

import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.fold import weight_matrix
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.passes.rotate_head_channels import HeadRotation, RotateHeadChannelsPass, block_diagonal_rotation
from qvla_compiler.passes.rotate_residual_stream import (
    CannotRotate, RotateResidualStreamPass, _rms_source, plan_residual_rotation)
from qvla_compiler.passes.smooth_linear_inputs import (
    InputGroup, SmoothLinearInputsPass, input_groups)
from qvla_compiler.smoothing_choice import (
    ChannelStats, SmoothingChoice, choose_rotation, choose_smoothing, smoothing_factors)
from qvla_compiler.core.probes import make_session, run_with_probes
from qvla_compiler.ir.producers import find_producer

_NO_ROTATION = "no foldable rotation: neither on a rotated residual stream nor an O projection's input (via V)"
_NO_ROTATION_AT_W4 = "head rotation is off by default for 4-bit weights (--rotate turns it on)"
_ROTATION_NOT_VALIDATED = "rotation not validated: no held-out calibration samples (a single one)"
_VERIFY_SAMPLES = 4
_VERIFY_TOL = 1e-4


def rotate_residual_streams(model: ir.Model, layers: list[LinearLayer], selected: list[LinearLayer],
                            buffer: CalibrationBuffer, seed: int = 0) -> tuple[set[str], str | None]:
    """QuaRot rotation of the stream the selected backbone linears read; verified in ORT, else undone.

    Returns the names of linears now reading the rotated stream, or the reason nothing was rotated.
    """
    by_output = {l.output.name: l for l in layers}
    seeds = []
    for l in selected:
        p = find_producer(l.node.inputs[0], l.in_features, by_output)
        if l.region == "llm" and p.kind == "norm" and p.beta is None:
            mul = l.node.inputs[0].producer()
            normed = next(i for i in mul.inputs if i is not p.gamma)
            seeds.append((l.in_features, _rms_source(normed)))
    seeds = [(c, h) for c, h in seeds if h is not None]
    if not seeds:
        return set(), "no RMS-normed backbone stream found"
    channels, stream = seeds[0]
    try:
        plan = plan_residual_rotation(stream, layers, channels)
    except CannotRotate as exc:
        return set(), f"residual stream not rotated: {exc}"
    feeds = next(buffer.batches(_VERIFY_SAMPLES))
    before = make_session(model, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC).run(None, feeds)
    saved = {name: v.const_value for name, v in model.graph.initializers.items()}
    RotateResidualStreamPass(plan, block_diagonal_rotation(channels, channels, seed))(model)
    after = make_session(model, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC).run(None, feeds)
    err = max(float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)) for a, b in zip(after, before))
    if err > _VERIFY_TOL:
        for name, tensor in saved.items():
            model.graph.initializers[name].const_value = tensor
        return set(), f"residual rotation changed the outputs by {err:.1e} (not a pure RMS-norm stream): undone"
    return {l.name for l, _ in plan.readers}, None


class _Observer:
    """Per-batch callback of the statistics pass: each smoothing group's ChannelStats (every step
    copy of its input pooled; fold = sample index mod 2, or batch index mod 2 for a value without a
    per-sample leading axis) and the last axis of every probed value."""

    def __init__(self, groups: list[InputGroup], buffer: CalibrationBuffer, batch: int,
                 extra: dict[str, tuple[int, list[ir.Value]]] | None = None):
        """`extra`: more ChannelStats to collect, key -> (channels, the values pooled into them)."""
        pooled = {g.key: (g.linears[0].in_features, g.xs) for g in groups} | (extra or {})
        self.stats = {k: ChannelStats(c, buffer.num_samples * len(xs)) for k, (c, xs) in pooled.items()}
        self.readers: dict[str, list[ChannelStats]] = {}
        for k, (_, xs) in pooled.items():
            for x in xs:
                self.readers.setdefault(x.name, []).append(self.stats[k])
        self.last_axis: dict[str, int] = {}
        self.batch, self.num_samples, self.start = batch, buffer.num_samples, 0

    def __call__(self, values: dict[str, np.ndarray]) -> None:
        samples = min(self.batch, self.num_samples - self.start)
        for name, v in values.items():
            for s in self.readers.get(name, ()):
                if v.ndim >= 2 and v.shape[0] == samples:
                    s.add(v, (self.start + np.arange(samples)) % 2)
                else:
                    s.add(v, (self.start // self.batch) % 2, samples)
            self.last_axis[name] = v.shape[-1]
        self.start += self.batch


def _choose_factors(groups: list[InputGroup], stats: dict[str, ChannelStats], config: QuantConfig,
                    transforms: dict[str, dict]) -> dict[str, np.ndarray]:
    """lambda per group key, for the groups that get smoothing; each choice recorded in transforms."""
    factors = {}
    for g in groups:
        weight = np.concatenate([weight_matrix(l.node) for l in g.linears], axis=1)
        if config.smooth_heldout:
            choice = choose_smoothing(stats[g.key], weight, config.smooth, config)
        else:
            lam = smoothing_factors(stats[g.key].total_absmax, np.abs(weight).max(axis=1), config.smooth)
            choice = SmoothingChoice(config.smooth, {}, lam)
        _record_smoothing(transforms, g, choice)
        if choice.factors is not None:
            factors[g.key] = choice.factors
    return factors


def _record_smoothing(transforms: dict[str, dict], group: InputGroup, choice: SmoothingChoice) -> None:
    entry = {"smooth_alpha": choice.alpha}
    if choice.validated:
        entry["smooth_heldout_error"] = {str(a): round(e, 5) for a, e in choice.heldout_error.items()}
    else:
        entry["smooth_validation"] = "alpha not validated: no held-out calibration samples (a single one), or smooth_heldout is off"
    if len(group.xs) > 1:
        entry["smooth_steps"] = len(group.xs)
    if choice.factors is not None:
        entry.update(smoothed=True, smooth_into=group.producer.reason)
    else:
        errors = choice.heldout_error
        best = min((a for a in errors if a > 0), key=errors.get)
        entry["smooth_skipped"] = (f"smoothing did not lower the held-out error on both folds ({errors[0.0]:.4f} "
                                   f"unsmoothed, {errors[best]:.4f} at the best alpha {best})")
    for l in group.members:
        transforms[l.name].update(entry)


def _rotation_stats_values(unique: dict[tuple[str, str], list[tuple]], transforms: dict[str, dict]):
    """The extra statistics the rotation check needs: O's input, and V's where V is quantized
    (in `transforms`), each pooled over the step copies sharing the weights."""
    extra = {}
    for key, copies in unique.items():
        o, v, _ = copies[0]
        extra[f"rotation-o:{key}"] = (o.in_features, [c[0].node.inputs[0] for c in copies])
        if v.name in transforms:
            extra[f"rotation-v:{key}"] = (v.in_features, [c[1].node.inputs[0] for c in copies])
    return extra


def _keep_rotation(rot: HeadRotation, copies: list[tuple], stats: dict[str, ChannelStats],
                   lam_of: dict[str, np.ndarray], config: QuantConfig, transforms: dict[str, dict]) -> bool:
    """The held-out check of one shared rotation (smoothing_choice.choose_rotation), recorded on
    every step copy's O projection."""
    o, v = rot.o, rot.v
    key = (v.weight.name, o.weight.name)
    v_term = None
    if f"rotation-v:{key}" in stats:
        w_v = weight_matrix(v.node)
        if o.name in lam_of:  # the O smoothing's 1/lambda lands on V's output columns
            w_v = w_v / lam_of[o.name][None, :]
        v_term = (stats[f"rotation-v:{key}"], w_v, lam_of.get(v.name))
    choice = choose_rotation(stats[f"rotation-o:{key}"], weight_matrix(o.node), lam_of.get(o.name),
                             block_diagonal_rotation(o.in_features, rot.block), config, v=v_term)
    entry = ({"rotate_heldout_error": {k: round(e, 5) for k, e in choice.heldout_error.items()}}
             if choice.validated else {"rotate_validation": _ROTATION_NOT_VALIDATED})
    if not choice.rotate:
        entry["rotate_skipped"] = (
            "head rotation did not lower the held-out error (O, plus V where quantized) on both folds "
            f"({choice.heldout_error['none']:.4f} without, {choice.heldout_error['rotated']:.4f} with)")
    for c in copies:
        transforms[c[0].name].update(entry)
    return choice.rotate


def reparameterize(model: ir.Model, layers: list[LinearLayer], selected: list[LinearLayer],
                   buffer: CalibrationBuffer | None, config: QuantConfig) -> dict[str, dict]:
    transforms = {l.name: {"smoothed": False, "rotated": False} for l in selected}
    if buffer is None or (config.smooth <= 0 and not config.rotate_heads and not config.rotate_residual):
        return transforms
    if config.rotate_residual:
        on_stream, why = rotate_residual_streams(model, layers, selected, buffer)
        for name, t in transforms.items():
            if name in on_stream:
                t.update(rotated=True, rotate_into="residual stream")
        if why:
            transforms = {n: {**t, "residual_rotation": why} for n, t in transforms.items()}
    groups, skipped = input_groups(selected, layers) if config.smooth > 0 else ([], {})
    for name, why in skipped.items():
        transforms[name]["smooth_skipped"] = why
    by_output = {(l.bias_add or l.node).outputs[0].name: l for l in layers}
    candidates = []
    if config.rotate_heads:
        for o in (l for l in selected if l.role == "o"):
            p = find_producer(o.node.inputs[0], o.in_features, by_output)
            if p.through_attention:
                candidates.append((o, p.linear, p.heads_value.name))
    # Steps that share V's and O's weights share one rotation: fold it once per weight.
    unique: dict[tuple[str, str], list[tuple]] = {}
    for o, v, hv in candidates:
        unique.setdefault((v.weight.name, o.weight.name), []).append((o, v, hv))
    heldout_rotation = config.rotate_heldout and buffer.num_samples > 1
    if config.rotate_heldout and not heldout_rotation:
        for o, _, _ in candidates:
            transforms[o.name]["rotate_validation"] = _ROTATION_NOT_VALIDATED
    extra = _rotation_stats_values(unique, transforms) if heldout_rotation else {}
    observed = _Observer(groups, buffer, config.calib_batch, extra)
    probes = [*observed.readers, *(c[2] for c in candidates)]
    if probes:
        run_with_probes(model, probes, buffer, config.calib_batch, observed)
    head_dim = observed.last_axis
    factors = _choose_factors(groups, observed.stats, config, transforms)
    lam_of = {l.name: factors[g.key] for g in groups if g.key in factors for l in g.members}
    rotations = [HeadRotation(v, o, math.gcd(config.rotate_block, head_dim[hv])) for o, v, hv in
                 (copies[0] for copies in unique.values())]
    if heldout_rotation:
        rotations = [rot for rot, copies in zip(rotations, unique.values())
                     if _keep_rotation(rot, copies, observed.stats, lam_of, config, transforms)]
    SmoothLinearInputsPass(groups, factors)(model)
    RotateHeadChannelsPass(rotations)(model)
    for rot in rotations:
        for o, v, _ in unique[(rot.v.weight.name, rot.o.weight.name)]:
            transforms[o.name].update(rotated=True, rotate_block=rot.block, rotate_into=v.name)
    if config.rotate_heads:
        for name, t in transforms.items():
            if not t["rotated"]:
                t.setdefault("rotate_skipped", _NO_ROTATION)
    elif config.rotate is None:
        for l in selected:
            if l.role == "o" and not transforms[l.name]["rotated"]:
                transforms[l.name]["rotate_skipped"] = _NO_ROTATION_AT_W4
    return transforms
