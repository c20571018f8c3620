"""The action head's attention sites ATM and OHB compare, and the float teacher's statistics there.

    sites      per action-head q weight: the attention logits it feeds (the Softmax input, or the
               logits inside a fused attention op, expanded in the probe session); per o weight:
               its output (qvla_compiler.ir.attention_sites.find_sites)
    teacher    logit std per head and O output RMS on the float model (`TeacherObserver`, one of
               CalibrateFloatModel's observers)

A q projection whose attention gives no logit statistics (a fused op that cannot be expanded, a
packed QKV whose Q block is not leading) is skipped with the reason (report: `atm_skipped`,
coverage gap `atm_skipped`). The model is not changed.
"""

from __future__ import annotations

import onnx_ir as ir

from qvla_compiler.ir.attention_sites import SiteStats, find_sites
from qvla_compiler.ir.results import AttentionSites, CompilePass, Observer, Results, Roles, TeacherStats


class FindAttentionSites(CompilePass):
    reads = (Roles,)
    writes = (AttentionSites,)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        self.results.put(AttentionSites(find_sites(self.results[Roles].layers)))
        return ir.passes.PassResult(model, modified=False)


class TeacherObserver(Observer):
    """The float model's logit std and O output RMS at the sites (what ATM and OHB match)."""

    reads = (AttentionSites,)
    writes = (TeacherStats,)

    def start(self, model: ir.Model, results: Results) -> list[str]:
        sites = results[AttentionSites].sites
        self.stats = SiteStats(sites)
        self.prepare = sites.expand_fused if sites.fused else None
        return sites.probe_names()

    def update(self, values) -> None:
        self.stats.update(values)

    def finish(self, results: Results) -> None:
        results.put(TeacherStats(self.stats.stats()))
