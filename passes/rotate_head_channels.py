"""Block-diagonal orthogonal rotation of an O projection's input, folded into V and W_o.

The O projection reads X = merge_heads(P V) with V = x W_v + b_v and P the softmax weights. For an
orthogonal R acting within each head (block diagonal, blocks dividing the head size),

    X R = merge_heads(P (V R)),   so   W_v' = W_v R,  b_v' = b_v R,  W_o' = R^T W_o

and X W_o = (X R)(R^T W_o) exactly. R's blocks are normalised Hadamard matrices (power-of-two size)
or seeded random orthogonal ones, of the configured size's gcd with the head size; with
--rotate-zigzag R = P B, DuQuant's zigzag permutation P of each head's channels by max|x| on the
buffer (qvla_compiler.core.rotation) before B. Unrolled steps sharing V's and O's weights share one
rotation, folded once per weight. Through a fused attention node (ONNX Attention, com.microsoft
MultiHeadAttention / GroupQueryAttention) the identity is the same (head h of the output reads head h
of V alone). An O projection whose block shares no factor with the head size, or whose fused V cannot
absorb R (packed QKV, a past cache, the op's own V bias, ...), is left alone with the reason recorded.

With `rotate_heldout` R is kept only where it lowers the two-fold held-out error of O (plus V where V
is quantized) on both folds (qvla_compiler.core.heldout), measured on the smoothed inputs and
weights. The head-size rules and the held-out error: docs/design-notes.md, *Head rotation*.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.heldout import FOLDS, ChannelStats, ChannelStatsObserver, check_columns, fold_rows, quantized_error
from qvla_compiler.core.probes import run_with_probes
from qvla_compiler.core.rotation import permuted_block_rotation, zigzag_permutation
from qvla_compiler.ir.results import CompileInputs, CompilePass, Results, Roles, Selection
from qvla_compiler.ir.fold import rotate_input_channels, rotate_output_channels, weight_matrix
from qvla_compiler.ir.linear import LinearLayer, by_output
from qvla_compiler.ir.producers import find_producer

_NO_ROTATION = "no foldable rotation: neither on a rotated residual stream nor an O projection's input (via V)"
_NO_ROTATION_AT_W4 = "head rotation is off by default for 4-bit weights (--rotate turns it on)"
_NOT_VALIDATED = "rotation not validated: no held-out calibration samples (a single one)"


@dataclasses.dataclass
class HeadRotation:
    v: LinearLayer
    o: LinearLayer
    block: int  # divides the head size
    perm: np.ndarray | None = None  # zigzag order of the channels within each head (--rotate-zigzag)

    def matrix(self, seed: int = 0) -> np.ndarray:
        return permuted_block_rotation(self.perm, self.o.in_features, self.block, seed)


class RotateHeadChannelsPass(ir.passes.InPlacePass):
    def __init__(self, rotations: Sequence[HeadRotation], seed: int = 0):
        super().__init__()
        self.rotations, self.seed = rotations, seed

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        for rot in self.rotations:
            r = rot.matrix(self.seed)
            rotate_output_channels(rot.v.node, rot.v.bias, r)
            rotate_input_channels(rot.o.node, r)
        return ir.passes.PassResult(model, modified=bool(self.rotations))


@dataclasses.dataclass
class RotationChoice:
    rotate: bool
    heldout_error: dict[str, float]  # "none" / "rotated" -> E; empty when not validated

    @property
    def validated(self) -> bool:
        return bool(self.heldout_error)


def choose_rotation(stats: ChannelStats, weight: np.ndarray, lam: np.ndarray | None, rotation: np.ndarray,
                    config, v: tuple[ChannelStats, np.ndarray, np.ndarray | None] | None = None,
                    seed: int = 0) -> RotationChoice:
    """Keep R only if it lowers E_f(R) on both folds (module docstring). `lam`: a smoothing of X
    still to apply (None: X and W as given); `v` = (V input's stats, W_v, V's lambda or None)."""
    terms = [(stats, weight, lam, False)] + ([(*v, True)] if v is not None else [])
    errors = {}
    for name, r in (("none", None), ("rotated", rotation)):
        per_term = [_fold_errors(s, w, l, config, r, columns, seed) for s, w, l, columns in terms]
        if any(e is None for e in per_term):
            return RotationChoice(True, {})
        errors[name] = [sum(e[f] for e in per_term) for f in range(FOLDS)]
    keep = all(a < b for a, b in zip(errors["rotated"], errors["none"]))
    return RotationChoice(keep, {k: float(np.sqrt(np.mean(e))) for k, e in errors.items()})


def _fold_errors(stats: ChannelStats, weight: np.ndarray, lam: np.ndarray | None, config,
                 rotation: np.ndarray | None, rotate_columns: bool, seed: int) -> list[float] | None:
    """Relative squared quantized error of X W on each fold (Q_x fitted on the other), with R on
    X's channels (X R, R^T W) or on W's output columns (W R); None without rows in both folds."""
    fits = fold_rows(stats)
    if fits is None:
        return None
    lam = np.ones(weight.shape[0], np.float32) if lam is None else np.asarray(lam, np.float32)
    w = check_columns(weight @ rotation if rotation is not None and rotate_columns else weight, seed)
    out = []
    for f in range(FOLDS):
        ref = fits[1 - f] @ w  # X W = (X R)(R^T W): the reference does not depend on an input rotation
        err = quantized_error(fits[f], fits[1 - f], w, ref, lam, config, None if rotate_columns else rotation)
        out.append(err / max(float((ref.astype(np.float64) ** 2).sum()), 1e-30))
    return out


class RotateHeadChannels(CompilePass):
    """The whole transform on a compile: find the O projections whose input is an attention's
    merged heads over a `v` linear, size each rotation by the head, check it on held-out samples
    when asked, fold; what each O projection got goes to its `transforms` record."""

    reads = (CompileInputs, Roles, Selection)
    writes = (Selection,)  # the transforms records

    def __init__(self, results: Results, seed: int = 0):
        super().__init__(results)
        self.seed = seed

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        config, buffer, selection = self.results.config, self.results.buffer, self.results[Selection]
        transforms = selection.transforms
        if buffer is None:
            return ir.passes.PassResult(model, modified=False)
        if not config.rotate_heads:
            if config.rotate is None:
                for l in selection.selected:
                    if l.role == "o" and not transforms[l.name]["rotated"]:
                        transforms[l.name]["rotate_skipped"] = _NO_ROTATION_AT_W4
            return ir.passes.PassResult(model, modified=False)
        outputs = by_output(self.results[Roles].layers)
        # (V weight, O weight) -> every step's (o, v, heads, head size known from a fused op or None)
        shared: dict[tuple[str, str], list[tuple]] = {}
        fused: set[tuple[str, str]] = set()
        for o in (l for l in selection.selected if l.role == "o"):
            p = find_producer(o.input, o.in_features, outputs)
            if p.through_attention:
                key = (p.linear.weight.name, o.weight.name)
                shared.setdefault(key, []).append((o, p.linear, p.heads_value, p.head_size))
                if p.fused is not None:
                    fused.add(key)
            elif p.fused is not None and not transforms[o.name]["rotated"]:
                transforms[o.name]["rotate_skipped"] = f"no head rotation through {p.fused}: {p.reason}"
        heldout = config.rotate_heldout and buffer.num_samples > 1
        if config.rotate_heldout and not heldout:
            for copies in shared.values():
                for o, *_ in copies:
                    transforms[o.name]["rotate_validation"] = _NOT_VALIDATED
        observed = self._measure(model, shared, heldout or config.rotate_zigzag)
        rotations = []
        for key, copies in shared.items():
            o, v, heads, head_size = copies[0]
            head = head_size if head_size is not None else observed.last_axis[heads.name]
            block = math.gcd(config.rotate_block, head)
            if key in fused and block < 2:
                for o, *_ in copies:
                    transforms[o.name]["rotate_skipped"] = (
                        f"head size {head} shares no factor with the rotation block {config.rotate_block}")
                continue
            rot = HeadRotation(v, o, block)
            if config.rotate_zigzag and head // block > 1:  # one block per head: nothing to deal out
                rot.perm = zigzag_permutation(observed.stats[f"o:{key}"].total_absmax, head, block)
            if not heldout or self._keep(rot, copies, observed.stats):
                rotations.append(rot)
                for o, v, *_ in copies:
                    transforms[o.name].update(rotated=True, rotate_block=rot.block, rotate_into=v.name,
                                                  **({"rotate_zigzag": True} if rot.perm is not None else {}))
        for t in transforms.values():
            if not t["rotated"]:
                t.setdefault("rotate_skipped", _NO_ROTATION)
        return RotateHeadChannelsPass(rotations, self.seed)(model)

    def _measure(self, model: ir.Model, shared: dict, heldout: bool) -> ChannelStatsObserver:
        """One ORT pass: each head value's last axis, and for the held-out check and the zigzag order
        the O input (and V's, where V is quantized) pooled over the step copies sharing the weights."""
        buffer, config, transforms = self.results.buffer, self.results.config, self.results[Selection].transforms
        pooled = {}
        for key, copies in shared.items() if heldout else ():
            o, v, *_ = copies[0]
            pooled[f"o:{key}"] = (o.in_features, [c[0].input for c in copies])
            if v.name in transforms:
                pooled[f"v:{key}"] = (v.in_features, [c[1].input for c in copies])
        observed = ChannelStatsObserver(pooled, buffer, config.calib_batch)
        probes = [*observed.readers, *(c[2].name for copies in shared.values() for c in copies if c[3] is None)]
        if probes:
            run_with_probes(model, list(dict.fromkeys(probes)), buffer, config.calib_batch, observed)
        return observed

    def _keep(self, rot: HeadRotation, copies: list[tuple], stats: dict[str, ChannelStats]) -> bool:
        """The held-out check of one shared rotation, recorded on every step copy's O projection."""
        key = (rot.v.weight.name, rot.o.weight.name)
        v_term = (stats[f"v:{key}"], weight_matrix(rot.v.node), None) if f"v:{key}" in stats else None
        choice = choose_rotation(stats[f"o:{key}"], weight_matrix(rot.o.node), None, rot.matrix(self.seed),
                                 self.results.config, v=v_term)
        entry = ({"rotate_heldout_error": {k: round(e, 5) for k, e in choice.heldout_error.items()}}
                 if choice.validated else {"rotate_validation": _NOT_VALIDATED})
        if not choice.rotate:
            entry["rotate_skipped"] = (
                "head rotation did not lower the held-out error (O, plus V where quantized) on both folds "
                f"({choice.heldout_error['none']:.4f} without, {choice.heldout_error['rotated']:.4f} with)")
        for o, *_ in copies:
            self.results[Selection].transforms[o.name].update(entry)
        return choice.rotate
