"""Each quantized weight rounded once onto its integer grid: to nearest, or by GPTQ.

    rtn    W_q = clamp(round(W / s_w)), s_w from the MSE-searched clip (core/quant_math.py)
    gptq   the same grid, rounded column by column with GPTQ's error feedback through
           H = sum X^T X over every input the weight multiplies (core/gptq.py)

A weight shared by unrolled denoise steps is rounded once and every step copy shares that
QuantizedWeight; the weight-only rest (--kept-float-weights, --attention-weights) is rounded to
nearest on the full grid (it meets no U8S8 GEMM). GPTQ is one transform here: `HessianObserver`
(one of CalibrateFloatModel's observers) groups the weights so one group's Hessians fit
--gptq-memory (8 K^2 bytes per distinct input set: q/k/v reading one norm share one; a weight's
step copies sum into one), accumulates the first group during the float run, and `RoundWeights`
collects each later group in its own pass over the buffer (the model is still float), factors
each H once per input set, and frees a group's Hessians and factors once its weights are rounded.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.float_types import linear_float_type, np_dtype
from qvla_compiler.core.gptq import HessianFactor, factor_hessian, gptq_quantize
from qvla_compiler.core.model_io import model_bytes
from qvla_compiler.core.probes import run_with_probes
from qvla_compiler.core.quant_math import QuantizedWeight, quantize_weight
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.results import CompileInputs, CompilePass, Observer, QuantizedWeights, Result, Results, Selection


class HessianAccumulator:
    """H = sum X^T X over streamed activations (..., K) (float64), and how many rows made it."""

    def __init__(self):
        self.h: np.ndarray | None = None
        self.rows = 0

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        x = x.reshape(-1, x.shape[-1])
        if self.h is None:
            self.h = np.zeros((x.shape[1], x.shape[1]), np.float64)
        self.h += x.T @ x
        self.rows += x.shape[0]


@dataclasses.dataclass(frozen=True)
class HessianGroup:
    """Weights rounded together, and the distinct inputs whose X^T X they need."""

    weights: tuple[str, ...]
    inputs: tuple[str, ...]
    bytes: int  # the inputs' float64 Hessians together


def hessian_budget(weight_bytes: int, megabytes: float | None) -> int:
    """Bytes of Hessians held at once: `megabytes`, or by default half the float model's weight
    bytes, at least 256 MB."""
    if megabytes is not None:
        return int(megabytes * 2**20)
    return max(256 * 2**20, weight_bytes // 2)


def hessian_groups(readers: Sequence[tuple[str, str, int]], budget_bytes: int) -> list[HessianGroup]:
    """`readers` = (weight key, input name, K) per linear, in the order their weights are rounded:
    the weights in that order, packed greedily into groups whose Hessians (8 K^2 bytes per distinct
    input) fit `budget_bytes`. Weights linked through a shared input form one unit (never split); a
    unit larger than the budget is a group of its own."""
    parent: dict[str, str] = {}

    def root(node: str) -> str:
        while parent.setdefault(node, node) != node:
            node = parent[node]
        return node

    width = {name: k for _, name, k in readers}
    for key, name, _ in readers:  # union-find over weights and the inputs they read
        parent[root(f"w:{key}")] = root(f"x:{name}")
    units: dict[str, tuple[dict, dict]] = {}  # root -> (weight keys, input names), first-seen order
    for key, name, _ in readers:
        keys, names = units.setdefault(root(f"w:{key}"), ({}, {}))
        keys[key] = names[name] = None
    groups: list[HessianGroup] = []
    for keys, names in units.values():
        size = sum(8 * width[n] ** 2 for n in names)
        if groups and groups[-1].bytes + size <= budget_bytes:
            last = groups.pop()
            groups.append(HessianGroup((*last.weights, *keys), (*last.inputs, *names), last.bytes + size))
        else:
            groups.append(HessianGroup(tuple(keys), tuple(names), size))
    return groups


@dataclasses.dataclass
class GptqHessians(Result):
    """The weight groups rounded together, and the accumulated H per input set (the first group's
    after the float run; RoundWeights adds and frees the others)."""
    groups: list[HessianGroup]
    hessians: dict[tuple[str, ...], HessianAccumulator]


def hessian_inputs(selected: list[LinearLayer]) -> dict[str, tuple[str, ...]]:
    """Weight key -> the distinct input tensors its linears multiply (first-seen order): the key of
    its Hessian, shared by the weights multiplying the same set."""
    inputs: dict[str, dict] = {}
    for l in selected:
        inputs.setdefault(l.weight_key, {})[l.input.name] = None
    return {k: tuple(v) for k, v in inputs.items()}


def _accumulate(hessians: dict[tuple[str, ...], HessianAccumulator], values: dict) -> None:
    """One batch into each set's H, its inputs in the set's order (the same sums whichever run
    collects a set)."""
    for names, accumulator in hessians.items():
        for name in names:
            if name in values:
                accumulator.update(values[name])


class HessianObserver(Observer):
    reads = (Selection,)
    writes = (GptqHessians,)

    def start(self, model: ir.Model, results: Results) -> list[str]:
        # the layout's linears only: a weight-only float remainder (the vision tower among it)
        # would add 8 K^2 bytes per input (GB at real size); it is rounded to nearest
        selected = results[Selection].selected
        width = {l.weight_key: l.in_features for l in selected}
        readers = [(key, names, width[key]) for key, names in hessian_inputs(selected).items()]
        self.groups = hessian_groups(readers, hessian_budget(model_bytes(model), results.config.gptq_memory))
        self.hessians = {names: HessianAccumulator() for names in self.groups[0].inputs} if readers else {}
        return [n for names in self.hessians for n in names]

    def update(self, values) -> None:
        _accumulate(self.hessians, values)

    def finish(self, results: Results) -> None:
        results.put(GptqHessians(self.groups, self.hessians))


class RoundWeights(CompilePass):
    reads = (CompileInputs, Selection)
    optional = (GptqHessians,)
    writes = (QuantizedWeights, GptqHessians)

    def __init__(self, results: Results):
        super().__init__(results)
        self._factors: dict[tuple[str, ...], HessianFactor] = {}  # an input set -> its factored H

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        config, selection = self.results.config, self.results[Selection]
        rest = {id(l) for l in selection.weight_only}
        gptq = self.results.get(GptqHessians) if config.weights == "gptq" else None
        if gptq is not None:
            self._inputs = hessian_inputs(selection.selected)
            self._group_of = {k: g for g in gptq.groups for k in g.weights}
        quantized: dict[str, QuantizedWeight] = {}
        for layer in selection.weight_quantized:
            key, weight_only = layer.weight_key, id(layer) in rest
            if key in quantized:
                continue
            w = layer.weight.const_value.numpy().astype(np.float32)
            w = w.T if layer.transposed else w
            bits = config.weight_only_bits(layer.region, layer.role) if weight_only else config.weight_bits
            grid = dict(bits=bits, block=weight_only_block(config, bits) if weight_only else config.weight_block,
                        divisors=config.clip_divisors, qmax=None if weight_only else config.weight_qmax,
                        scale_dtype=np_dtype(linear_float_type(layer.node)))
            if gptq is not None and not weight_only:
                quantized[key] = gptq_quantize(w, self._hessian(model, key, gptq), **grid)
                self._release(key, quantized, gptq)
            else:
                quantized[key] = quantize_weight(w, **grid)
        entries = {}
        if gptq is not None:
            entries["gptq"] = {"hessian_groups": len(gptq.groups),
                               "largest_group_mb": round(max((g.bytes for g in gptq.groups), default=0) / 2**20, 1)}
        self.results.put(QuantizedWeights(quantized, entries))
        return ir.passes.PassResult(model, modified=False)

    def _hessian(self, model: ir.Model, weight_key: str, gptq: GptqHessians) -> HessianFactor:
        """The factored H of the weight's input set; a group not collected yet is collected now, in
        one pass over the buffer. Weights reading the same inputs share one factorisation, which
        reuses the accumulator's memory (at K = 16384 each H is 2 GB)."""
        names = self._inputs[weight_key]
        if names not in self._factors:
            if names not in gptq.hessians:
                group = self._group_of[weight_key]
                self._collect(model, [s for s in group.inputs if s not in gptq.hessians], gptq)
            h, gptq.hessians[names].h = gptq.hessians[names].h, None
            self._factors[names] = factor_hessian(h, self.results.config.gptq_damp, self.results.config.act_order,
                                                  overwrite=True)
        return self._factors[names]

    def _collect(self, model: ir.Model, sets, gptq: GptqHessians) -> None:
        fresh = {names: HessianAccumulator() for names in sets}
        run_with_probes(model, list(dict.fromkeys(n for names in fresh for n in names)), self.results.buffer,
                        self.results.config.calib_batch, lambda values: _accumulate(fresh, values))
        gptq.hessians.update(fresh)

    def _release(self, weight_key: str, quantized: dict, gptq: GptqHessians) -> None:
        """Free a group's Hessians and factors once all of its weights are rounded (the budget holds
        one group)."""
        group = self._group_of[weight_key]
        if all(k in quantized for k in group.weights):
            for names in group.inputs:
                gptq.hessians.pop(names, None)
                self._factors.pop(names, None)


def weight_only_block(config, bits: int) -> int:
    """Weight-only int4 gets blocks of 32 along K unless --weight-block says otherwise: MatMulNBits
    runs blocks anyway (a per-channel scale is repeated per block), so they cost no time."""
    return config.weight_block or (32 if bits == 4 else 0)
