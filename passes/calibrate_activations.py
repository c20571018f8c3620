"""Static activation scales and the teacher's ATM/OHB statistics, from one ORT pass over the buffer.

Run on the float model as reparameterization left it (smoothed, rotated), before any QDQ:

    s_x = c(|x|) / qmax                 one scale per stored weight (its unrolled steps pooled), or
                                        per MatMul node with per_step_scales; c = the act_percentile
                                        of |x|, or with act_clip mse the clip of least expected
                                        squared error (core/quant_math.py)

|x| is streamed into one histogram per distinct input tensor (no activation of the whole buffer
is held). With --weights gptq the same stream accumulates H = sum X^T X per distinct *set* of
inputs a selected weight multiplies (`hessian_inputs`: q/k/v reading one norm share one; a weight
shared by unrolled denoise steps sums its steps' inputs into one, batch by batch in the set's
order, so the memory does not grow with the steps; core/gptq.py; 8 K^2 bytes each), for the
first group of weights that fits --gptq-memory (QuantizeLinears collects the others, a group at a
time). The same pass probes the sites ATM and OHB compare against (qvla_compiler.ir.
attention_sites: action-head logits per q weight, O outputs per o weight): the teacher.
"""

from __future__ import annotations

from collections import defaultdict

import onnx_ir as ir

from qvla_compiler.core.gptq import HessianAccumulator, hessian_budget, hessian_groups
from qvla_compiler.core.model_io import model_bytes
from qvla_compiler.core.probes import run_with_probes
from qvla_compiler.core.quant_math import StreamingAbsHistogram, activation_clip, activation_scale
from qvla_compiler.ir.attention_sites import find_sites, measure
from qvla_compiler.ir.context import CompileContext
from qvla_compiler.ir.linear import LinearLayer


class CalibrateActivations(ir.passes.InPlacePass):
    def __init__(self, context: CompileContext):
        super().__init__()
        self.context = context

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        ctx, config = self.context, self.context.config
        ctx.sites = find_sites(ctx.layers if ctx.buffer is not None and (config.atm or config.ohb) else [])
        if ctx.buffer is None:
            return ir.passes.PassResult(model, modified=False)
        selected = ctx.selected
        hists = {l.input.name: StreamingAbsHistogram() for l in selected} if config.act_bits else {}
        if config.weights == "gptq":
            # the layout's linears only: a weight-only float remainder (the vision tower among it)
            # would add 8 K^2 bytes per input (GB at real size); it is rounded to nearest
            width = {l.weight_key: l.in_features for l in selected}
            readers = [(key, names, width[key]) for key, names in hessian_inputs(selected).items()]
            ctx.hessian_groups = hessian_groups(readers, hessian_budget(model_bytes(model), config.gptq_memory))
            ctx.calibration["gptq"] = {"hessian_groups": len(ctx.hessian_groups),
                                       "largest_group_mb": round(max((g.bytes for g in ctx.hessian_groups), default=0) / 2**20, 1)}
            ctx.hessians = {names: HessianAccumulator() for names in ctx.hessian_groups[0].inputs} if readers else {}
        probes = list(dict.fromkeys([*hists, *(n for names in ctx.hessians for n in names)]))

        def observe(values):
            for name, v in values.items():
                if name in hists:
                    hists[name].update(v)
            _accumulate(ctx.hessians, values)

        ctx.teacher = measure(model, ctx.sites, ctx.buffer, config.calib_batch, extra_probes=probes, on_extra=observe)
        if hists:
            ctx.act_scales = activation_scales(selected, hists, config)
        if config.layer_error:  # the reference of passes/measure_layer_error.py
            ctx.float_model = model.clone()
        return ir.passes.PassResult(model, modified=False)


def hessian_inputs(selected: list[LinearLayer]) -> dict[str, tuple[str, ...]]:
    """Weight key -> the distinct input tensors its linears multiply (first-seen order): the key of
    its Hessian in ctx.hessians, shared by the weights multiplying the same set."""
    inputs: dict[str, dict] = {}
    for l in selected:
        inputs.setdefault(l.weight_key, {})[l.input.name] = None
    return {k: tuple(v) for k, v in inputs.items()}


def _accumulate(hessians: dict[tuple[str, ...], HessianAccumulator], values: dict) -> None:
    """One batch into each set's H, its inputs in the set's order (the same sums whichever pass
    collects a set)."""
    for names, accumulator in hessians.items():
        for name in names:
            if name in values:
                accumulator.update(values[name])


def accumulate_hessians(model: ir.Model, sets, ctx: CompileContext) -> None:
    """H of each input set in `sets` into ctx.hessians: one ORT pass over the buffer (the model is
    still float: QuantizeLinears collects a group before it inserts any QDQ)."""
    fresh = {names: HessianAccumulator() for names in sets}
    run_with_probes(model, list(dict.fromkeys(n for names in fresh for n in names)), ctx.buffer, ctx.config.calib_batch,
                    lambda values: _accumulate(fresh, values))
    ctx.hessians.update(fresh)


def activation_scales(selected: list[LinearLayer], hists: dict[str, StreamingAbsHistogram], config) -> dict[str, float]:
    """Static activation scale per selected MatMul node name (shared by a weight's steps unless per-step)."""
    groups: dict[str, list[LinearLayer]] = defaultdict(list)
    for l in selected:
        groups[l.node.name if config.per_step_scales else l.weight_key].append(l)
    scales = {}
    for members in groups.values():
        merged = StreamingAbsHistogram()
        for value_name in dict.fromkeys(l.input.name for l in members):
            merged = merged.merge(hists[value_name])
        clip = activation_clip(merged, config.act_clip, config.act_percentile, config.act_bits)
        scale = float(activation_scale(clip, config.act_bits))
        scales.update({l.node.name: scale for l in members})
    return scales
