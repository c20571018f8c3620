"""Attention Temperature Matching (ATM): per-head logit temperature folded into W_q.

Quantization upstream of a DiT attention changes the spread of its logits L = Q K^T / sqrt(d) and
so the softmax temperature. On the calibration buffer, per head h,

    alpha_h = Std(L_teacher,h) / (Std(L_student,h) + 1e-6),  clipped to [0.8, 1.25],
    alpha_h = 1 where |alpha_h - 1| < 0.05 (neutral band, --atm-neutral: do not chase noise),

with masked logits excluded. Multiplying head h's logits by alpha_h is exactly multiplying the
q projection's output channels of head h (columns h*d .. (h+1)*d - 1 of W_q, and b_q) by alpha_h,
because L is linear in q. So the fold changes constants only: no node is added or reordered.
Attention written as one node (ONNX Attention, com.microsoft MultiHeadAttention /
GroupQueryAttention) is measured on an expansion of it in the probe copy only
(qvla_compiler.ir.attention_sites), alpha still folding into W_q (a packed QKV projection's Q
columns); forms the expansion does not cover get no ATM, the report's `atm_skipped` says why. Why
W_q and not the op's `scale`: docs/design-notes.md, *ATM on fused attention*.

On a compile (FoldAttentionTemperature, reads AttentionSites and TeacherStats): the student is
the QDQ model measured here; the logit std of teacher, student and student after the fold go to
the report (`logit_std`) for every q site, the alphas to `atm`, and the statistics after the fold
to StudentStats, which OHB balances from. `--no-atm` leaves this pass out of the pipeline.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.ir.attention_sites import measure
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.fold import scale_output_channels
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.results import AtmRecord, AttentionSites, CompileInputs, CompilePass, OutputGains, StudentStats, TeacherStats

ALPHA_CLIP = (0.8, 1.25)


def attention_temperature(std_teacher: np.ndarray, std_student: np.ndarray, clip=ALPHA_CLIP,
                          neutral: float = QuantConfig.atm_neutral) -> np.ndarray:
    alpha = np.asarray(std_teacher, np.float64) / (np.asarray(std_student, np.float64) + 1e-6)
    alpha = np.clip(alpha, *clip)
    return np.where(np.abs(alpha - 1.0) < neutral, 1.0, alpha).astype(np.float32)


@dataclasses.dataclass
class HeadScale:
    q: LinearLayer  # one q linear; others sharing its weight are covered by the same fold
    alpha: np.ndarray  # (heads,)
    q_channels: int | None = None  # leading output channels that are Q (packed QKV); None: all


class FoldAttentionTemperaturePass(ir.passes.InPlacePass):
    def __init__(self, folds: Sequence[HeadScale]):
        super().__init__()
        self.folds = folds
        self.factors: dict[str, np.ndarray] = {}  # weight key -> output-channel factor folded

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        modified = False
        for fold in self.folds:
            if np.all(fold.alpha == 1.0):
                continue
            heads = fold.alpha.size
            channels = fold.q.out_features if fold.q_channels is None else fold.q_channels
            if channels % heads or channels > fold.q.out_features:
                raise ValueError(f"{fold.q.name}: {channels} channels do not split into {heads} heads")
            factor = np.repeat(fold.alpha, channels // heads)  # head-major channel layout
            if channels < fold.q.out_features:  # packed QKV: K and V columns keep their scale
                factor = np.concatenate([factor, np.ones(fold.q.out_features - channels, factor.dtype)])
            scale_output_channels(fold.q.node, fold.q.bias, factor)
            self.factors[fold.q.weight_key] = factor
            modified = True
        return ir.passes.PassResult(model, modified=modified)


class FoldAttentionTemperature(CompilePass):
    """ATM on a compile: alpha per head of every action-head q weight, from the teacher's and the
    QDQ student's logit std."""

    reads = (CompileInputs, AttentionSites, TeacherStats)
    optional = (OutputGains,)
    writes = (AtmRecord, StudentStats, OutputGains)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        sites, teacher = self.results[AttentionSites].sites, self.results[TeacherStats].stats
        if not (sites.q or sites.o):
            return ir.passes.PassResult(model, modified=False)
        config, buffer = self.results.config, self.results.buffer
        student = measure(model, sites, buffer, config.calib_batch)
        folds = [HeadScale(sites.q[k], attention_temperature(teacher.logit_std[k], student.logit_std[k],
                                                             neutral=config.atm_neutral), sites.q_channels.get(k))
                 for k in sites.q]
        fold_pass = FoldAttentionTemperaturePass(folds)
        result = fold_pass(model)
        self.results.setdefault(OutputGains()).record(fold_pass.factors)
        after = measure(model, sites, buffer, config.calib_batch)
        report = {"atm": {f.q.name: f.alpha.tolist() for f in folds},
                  "logit_std": {q.name: {"teacher": teacher.logit_std[k].tolist(), "student": student.logit_std[k].tolist(),
                                         "student_atm": after.logit_std[k].tolist()} for k, q in sites.q.items()}}
        if sites.skipped:
            report["atm_skipped"] = dict(sites.skipped)
        self.results.put(AtmRecord(report))
        self.results.put(StudentStats(after))
        return result
