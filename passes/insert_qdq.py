"""Insert canonical QDQ on the selected linears.

For a linear y = x @ W (+ b) the pass writes

    W_q, s_w     = integer weight and its scale(s)          (computed before the pass)
    x_dq         = DequantizeLinear(QuantizeLinear(x, s_x, 128), s_x, 128)  A8: uint8 zero point 128
                 = DequantizeLinear(QuantizeLinear(x, s_x, output_dtype=INT4), s_x)   A4: no zero point
    y            = MatMul(x_dq, DequantizeLinear(W_q, s_w)) (+ b)

so the float value of every quantized linear is exactly x_dq @ (s_w * W_q). The linear is a MatMul
(a Gemm is split first: passes/split_gemm.py), the form every runtime's QDQ fusion recognises.
Weights shared by several MatMuls (one per unrolled denoising step) get one DequantizeLinear; inputs
shared by several linears with the same activation scale (q/k/v reading one norm output) get one
Q/DQ pair. Weight-only schemes (activation bits None) skip the activation pair. Scales are stored in
the float type of the tensor they scale (the weight scale in the type the MatMul computes in, the
activation scale in x's), so a float16 or bfloat16 model stays in its type; the clip search rounds to
the scales as stored (core.quant_math.representable_scale). The uint8 A8 grid equals int8 with zero
point 0 (q_u8 = q_s8 + 128). Why uint8 at A8 and the 2-input QuantizeLinear at A4 (ONNX Runtime
rewrites that compute another model otherwise): docs/design-notes.md, *QDQ zero points*.

On a compile (InsertQdq) the weights come rounded (passes/round_weights.py: every step copy of a
weight shares its one QuantizedWeight) and the activation scales from `ActivationRanges`, an
observer of the float run (passes/calibrate_float_model.py):

    s_x = c(|x|) / qmax      one scale per stored weight (its unrolled steps pooled), or per MatMul
                             node with --per-step-scales; c = the --act-percentile of |x|, or with
                             --act-clip mse the clip of least expected squared error
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.float_types import graph_float_types, linear_float_type, np_dtype, type_name
from qvla_compiler.core.quant_math import (QuantizedWeight, StreamingAbsHistogram, activation_clip, activation_scale,
                                           representable_scale)
from qvla_compiler.ir.build import add_initializer, opset_version, remove_dead
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.results import (ActivationScales, CompilePass, DtypeRecord, Observer, OpsetConversion,
                                      QuantizedWeights, Results, Selection)

_INT_TYPES = {4: ir.DataType.INT4, 8: ir.DataType.INT8}
_ACT_ZERO_POINT_U8 = 128  # A8 activations: uint8, zero point 128 = int8's grid (module docstring)


@dataclasses.dataclass
class LinearQuantPlan:
    layer: LinearLayer
    weight: QuantizedWeight  # shared object for MatMuls that share the weight
    act_scale: float | None  # None = weight-only
    act_bits: int | None


class InsertQdqPass(ir.passes.InPlacePass):
    def __init__(self, plans: Sequence[LinearQuantPlan]):
        super().__init__()
        self.plans = plans

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        graph = model.graph
        weight_dq: dict[int, ir.Value] = {}
        act_dq: dict[tuple[str, float, int], ir.Value] = {}
        for plan in self.plans:
            node = plan.layer.node
            if node.op_type != "MatMul":
                raise ValueError(f"{node.name}: QDQ goes on a MatMul; split a {node.op_type} first (SplitGemm)")
            key = id(plan.weight)
            if key not in weight_dq:
                weight_dq[key] = _dequantized_weight(graph, node, plan)
            old_b = node.inputs[1]
            node.replace_input_with(1, weight_dq[key])
            remove_dead(graph, old_b)
            if plan.act_bits is not None:
                x = node.inputs[0]
                akey = (x.name, float(plan.act_scale), plan.act_bits)
                if akey not in act_dq:
                    act_dq[akey] = _fake_quant(graph, node, x, plan.act_scale, plan.act_bits)
                node.replace_input_with(0, act_dq[akey])
        return ir.passes.PassResult(model, modified=bool(self.plans))


def _scale_initializer(graph: ir.Graph, base: str, scale, dtype: ir.DataType) -> ir.Value:
    """A scale stored in `dtype`, the float type of the tensor it scales (float32 as before)."""
    if dtype == ir.DataType.FLOAT:
        return add_initializer(graph, base, np.asarray(scale, np.float32))
    return add_initializer(graph, base, representable_scale(scale, np_dtype(dtype)).astype(np_dtype(dtype)))


def _dequantized_weight(graph: ir.Graph, node: ir.Node, plan: LinearQuantPlan) -> ir.Value:
    qw = plan.weight
    base = plan.layer.weight.name or node.name
    q = add_initializer(graph, f"{base}_q{qw.bits}", qw.q, _INT_TYPES[qw.bits])
    scale = _scale_initializer(graph, f"{base}_scale", qw.scale, linear_float_type(node))
    attrs = {"axis": 1} if qw.block == 0 else {"axis": 0, "block_size": qw.block}
    dq = ir.node("DequantizeLinear", [q, scale], attrs, name=f"{base}_dq")
    graph.insert_before(graph.node(0), dq)  # reads constants only: valid anywhere, first is simplest
    return dq.outputs[0]


def _fake_quant(graph: ir.Graph, node: ir.Node, x: ir.Value, scale: float, bits: int) -> ir.Value:
    base = x.name or node.name
    s = _scale_initializer(graph, f"{base}_act_scale", np.array(scale, np.float32), linear_float_type(node))
    if bits == 4:  # no zero-point input (module docstring: ORT's ReluQuantFusion)
        q = ir.node("QuantizeLinear", [x, s], {"output_dtype": _INT_TYPES[bits]}, name=f"{base}_q")
        q.outputs[0].dtype = _INT_TYPES[bits]
        dq = ir.node("DequantizeLinear", [q.outputs[0], s], name=f"{base}_dq")
    else:
        zp = add_initializer(graph, f"{base}_act_zp", np.array(_ACT_ZERO_POINT_U8, np.uint8), ir.DataType.UINT8)
        q = ir.node("QuantizeLinear", [x, s, zp], name=f"{base}_q")
        dq = ir.node("DequantizeLinear", [q.outputs[0], s, zp], name=f"{base}_dq")
    # Insert right after x's producer so every consumer of x (in any step) sees a defined value.
    anchor = x.producer()
    if anchor is None:
        graph.insert_before(graph.node(0), [q, dq])
    else:
        graph.insert_after(anchor, [q, dq])
    return dq.outputs[0]


class ActivationRanges(Observer):
    """|x| of every selected linear's input streamed into one histogram per distinct tensor (no
    activation of the whole buffer is held); the static scales from them (`activation_scales`)."""

    reads = (Selection,)
    writes = (ActivationScales,)

    def start(self, model: ir.Model, results: Results) -> list[str]:
        self.selected = results[Selection].selected
        self.hists = {l.input.name: StreamingAbsHistogram() for l in self.selected}
        return list(self.hists)

    def update(self, values) -> None:
        for name, v in values.items():
            if name in self.hists:
                self.hists[name].update(v)

    def finish(self, results: Results) -> None:
        results.put(ActivationScales(activation_scales(self.selected, self.hists, results.config)))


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


class InsertQdq(CompilePass):
    """QDQ on every weight-quantized linear of a compile (its Gemms already split): the rounded
    weights (RoundWeights), the static activation scales (ActivationRanges) on the selection."""

    reads = (Selection, QuantizedWeights, OpsetConversion)
    optional = (ActivationScales,)
    writes = (DtypeRecord,)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        config, selection = self.results.config, self.results[Selection]
        weights = self.results[QuantizedWeights].weights
        scales = self.results.get(ActivationScales)
        scales = scales.scales if scales is not None else {}
        rest = {id(l) for l in selection.weight_only}
        layers = selection.weight_quantized
        types = {l.node.name: linear_float_type(l.node) for l in layers}
        _check_opset(model, set(types.values()))
        plans = [LinearQuantPlan(l, weights[l.weight_key], None if id(l) in rest else scales.get(l.node.name),
                                 None if id(l) in rest else config.act_bits) for l in layers]
        self.results.put(DtypeRecord({"dtype": dtype_report(model, types, self.results[OpsetConversion].converted_from)}))
        return InsertQdqPass(plans)(model)


def _check_opset(model: ir.Model, types: set[ir.DataType]) -> None:
    """QuantizeLinear / DequantizeLinear take float16 / bfloat16 from opset 19: the compile
    converts such a model first (ConvertOpset), before any pass holds its nodes."""
    if opset_version(model) < 19 and not types <= {ir.DataType.FLOAT}:
        raise RuntimeError(f"{'/'.join(sorted(map(type_name, types)))} linears at opset "
                           f"{opset_version(model)}: ConvertOpset(21) did not run")


def dtype_report(model: ir.Model, types: dict[str, ir.DataType], converted_from: int | None) -> dict:
    """The report's `dtype` entry: the float type(s) the quantized linears compute in (`model`),
    the type their scales are stored in, and (the lowering adds) Casts at kernel boundaries."""
    names = sorted({type_name(t) for t in types.values()}) or sorted(map(type_name, graph_float_types(model))) or ["float32"]
    model_type = names[0] if len(names) == 1 else "mixed"
    entry = {"model": model_type, "scales": model_type if len(names) == 1 else names, "kernel_casts": 0}
    if len(names) > 1:
        entry["linears"] = {t: sum(type_name(v) == t for v in types.values()) for t in names}
    if converted_from is not None:
        entry["opset_converted_from"] = converted_from
    return entry
