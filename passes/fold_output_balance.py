"""Output Head Balancing (OHB): per-layer residual gain folded into W_o and b_o.

Quantization changes how much energy an attention block injects into the residual stream. On the
calibration buffer, per DiT attention layer, with y the O projection's output,

    RMS = sqrt(mean(y^2) + 1e-12),   log beta = log(RMS_teacher / RMS_student) clamped to [-0.3, 0.3],
    beta = 1 where |log beta| < 0.03,

and y' = beta * y is folded into the O projection's weight and bias (or its dequantize scale):
constants only, no node added.

On a compile (FoldOutputBalance, reads AttentionSites and TeacherStats) the student is the QDQ
model after ATM (StudentStats, which ATM measured after its fold), so beta corrects what ATM left;
with --no-atm this pass measures the student itself. The betas go to the report (`ohb`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.attention_sites import measure
from qvla_compiler.ir.fold import scale_output_channels
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.results import AttentionSites, CompileInputs, CompilePass, OhbRecord, OutputGains, StudentStats, TeacherStats

LOG_BETA_CLAMP = 0.3


def output_balance(rms_teacher: float, rms_student: float, clamp: float = LOG_BETA_CLAMP,
                   neutral: float = QuantConfig.ohb_neutral) -> float:
    log_beta = float(np.clip(np.log(rms_teacher / max(rms_student, 1e-12)), -clamp, clamp))
    return 1.0 if abs(log_beta) < neutral else float(np.exp(log_beta))


@dataclasses.dataclass
class LayerGain:
    o: LinearLayer
    beta: float


class FoldOutputBalancePass(ir.passes.InPlacePass):
    def __init__(self, folds: Sequence[LayerGain]):
        super().__init__()
        self.folds = folds
        self.factors: dict[str, np.ndarray] = {}  # weight key -> output-channel factor folded

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        modified = False
        for fold in self.folds:
            if fold.beta == 1.0:
                continue
            factor = np.full(fold.o.out_features, fold.beta, np.float32)
            scale_output_channels(fold.o.node, fold.o.bias, factor)
            self.factors[fold.o.weight_key] = factor
            modified = True
        return ir.passes.PassResult(model, modified=modified)


class FoldOutputBalance(CompilePass):
    """OHB on a compile: beta per action-head O weight, from the teacher's and the student's
    output RMS (after ATM when it ran)."""

    reads = (CompileInputs, AttentionSites, TeacherStats)
    optional = (StudentStats, OutputGains)
    writes = (OhbRecord, OutputGains)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        sites, teacher = self.results[AttentionSites].sites, self.results[TeacherStats].stats
        if not (sites.q or sites.o):
            return ir.passes.PassResult(model, modified=False)
        config = self.results.config
        student = self.results.get(StudentStats)
        student = (student.stats if student is not None
                   else measure(model, sites, self.results.buffer, config.calib_batch))
        gains = [LayerGain(sites.o[k], output_balance(teacher.output_rms[k], student.output_rms[k],
                                                      neutral=config.ohb_neutral))
                 for k in sites.o]
        self.results.put(OhbRecord({"ohb": {g.o.name: g.beta for g in gains}}))
        fold_pass = FoldOutputBalancePass(gains)
        result = fold_pass(model)
        self.results.setdefault(OutputGains()).record(fold_pass.factors)
        return result
