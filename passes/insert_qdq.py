"""Insert canonical QDQ on the selected linears.

For a linear y = x @ W (+ b) the pass writes

    W_q, s_w     = integer weight and its scale(s)          (computed before the pass)
    x_dq         = DequantizeLinear(QuantizeLinear(x, s_x, 128), s_x, 128)  A8: uint8 zero point 128
                 = DequantizeLinear(QuantizeLinear(x, s_x, output_dtype=INT4), s_x)   A4: no zero point
    y            = MatMul(x_dq, DequantizeLinear(W_q, s_w)) (+ b)

so the float value of every quantized linear is exactly x_dq @ (s_w * W_q). Gemm linears are first
rewritten as MatMul(+Add) (passes/split_gemm.py), the form every runtime's QDQ fusion recognises.
Weights shared by several MatMuls (one per unrolled denoising step) get one DequantizeLinear; inputs
shared by several linears with the same activation scale (q/k/v reading one norm output) get one
Q/DQ pair. Weight-only schemes (activation bits None) skip the activation pair. Scales are stored in
the float type of the tensor they scale (the weight scale in the type the MatMul computes in, the
activation scale in x's), so a float16 or bfloat16 model stays in its type; the clip search rounds to
the scales as stored (core.quant_math.representable_scale). The uint8 A8 grid equals int8 with zero
point 0 (q_u8 = q_s8 + 128). Why uint8 at A8 and the 2-input QuantizeLinear at A4 (ONNX Runtime
rewrites that compute another model otherwise): docs/design-notes.md, *QDQ zero points*.

On a compile (QuantizeLinears) each stored weight is rounded once, to nearest on the symmetric
grid with the MSE-searched clip of core.quant_math.quantize_weight (--weights gptq: onto the same
grid with GPTQ's error feedback, core.gptq), and every step copy reading it shares that one
QuantizedWeight; activation scales come from CalibrateActivations.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.gptq import HessianFactor, factor_hessian, gptq_quantize
from qvla_compiler.core.quant_math import QuantizedWeight, quantize_weight, representable_scale
from qvla_compiler.ir.build import add_initializer, opset_version, remove_dead
from qvla_compiler.ir.context import CompileContext
from qvla_compiler.core.float_types import graph_float_types, linear_float_type, np_dtype, type_name
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.passes.calibrate_activations import accumulate_hessians, hessian_inputs
from qvla_compiler.passes.split_gemm import split_gemm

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
            if node.op_type == "Gemm":
                node = split_gemm(graph, plan.layer).node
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


class QuantizeLinears(ir.passes.InPlacePass):
    """QDQ on every selected linear of a compile (its Gemms already split)."""

    def __init__(self, context: CompileContext):
        super().__init__()
        self.context = context
        self._groups = None  # weight key -> its HessianGroup, built on first use
        self._factors: dict[tuple[str, ...], HessianFactor] = {}  # a weight's input set -> its factored H
        self._inputs: dict[str, tuple[str, ...]] | None = None

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        ctx, config = self.context, self.context.config
        rest = {id(l) for l in ctx.weight_only}
        layers = ctx.weight_quantized
        types = {l.node.name: linear_float_type(l.node) for l in layers}
        self._check_opset(model, set(types.values()))
        quantized: dict[str, QuantizedWeight] = {}
        plans = []
        for layer in layers:
            key, weight_only = layer.weight_key, id(layer) in rest
            if key not in quantized:
                w = layer.weight.const_value.numpy().astype(np.float32)
                w = w.T if layer.transposed else w
                if config.layer_error and not weight_only:  # MeasureLayerError reads the layout's linears
                    ctx.float_weights[key] = w
                # the weight-only rest meets no U8S8 GEMM (float in `qdq`, MatMulNBits in ORT, which
                # does not saturate on full-range int8 codes: tested), so the full grid
                bits = config.weight_only_bits(layer.region, layer.role) if weight_only else config.weight_bits
                grid = dict(bits=bits, block=weight_only_block(config, bits) if weight_only else config.weight_block,
                            divisors=config.clip_divisors, qmax=None if weight_only else config.weight_qmax,
                            scale_dtype=np_dtype(types[layer.node.name]))
                if config.weights == "gptq" and not weight_only:
                    quantized[key] = gptq_quantize(w, self._hessian(model, key), **grid)
                    self._release(key, quantized)
                else:
                    quantized[key] = quantize_weight(w, **grid)
            plans.append(LinearQuantPlan(layer, quantized[key], None if weight_only else ctx.act_scales.get(layer.node.name),
                                         None if weight_only else config.act_bits))
        ctx.calibration["dtype"] = dtype_report(model, types, ctx.opset_converted_from)
        return InsertQdqPass(plans)(model)

    def _hessian(self, model: ir.Model, weight_key: str) -> HessianFactor:
        """H = sum X^T X over every input the weight multiplies (each distinct tensor once: q/k/v may
        share one; the unrolled steps that share the weight summed), factored. Accumulated per set
        of inputs (calibrate_activations.hessian_inputs): a group not collected yet is collected now,
        in one pass over the buffer (the model has no QDQ before InsertQdqPass). Weights reading the
        same inputs share one factorisation, which reuses the accumulator's memory (at K = 16384
        each H is 2 GB)."""
        ctx, config = self.context, self.context.config
        names = self._inputs_of(weight_key)
        if names not in self._factors:
            if names not in ctx.hessians:
                group = self._group_of(weight_key)
                accumulate_hessians(model, [s for s in group.inputs if s not in ctx.hessians], ctx)
            h, ctx.hessians[names].h = ctx.hessians[names].h, None
            self._factors[names] = factor_hessian(h, config.gptq_damp, config.act_order, overwrite=True)
        return self._factors[names]

    def _inputs_of(self, weight_key: str) -> tuple[str, ...]:
        if self._inputs is None:  # weight key -> the distinct inputs it multiplies, built once
            self._inputs = hessian_inputs(self.context.selected)
        return self._inputs[weight_key]

    def _release(self, weight_key: str, quantized: dict) -> None:
        """Free a group's Hessians and factors once all of its weights are rounded (the budget holds
        one group)."""
        group = self._group_of(weight_key)
        if all(k in quantized for k in group.weights):
            for names in group.inputs:
                self.context.hessians.pop(names, None)
                self._factors.pop(names, None)

    def _group_of(self, weight_key: str):
        if self._groups is None:
            self._groups = {k: g for g in self.context.hessian_groups for k in g.weights}
        return self._groups[weight_key]

    @staticmethod
    def _check_opset(model: ir.Model, types: set[ir.DataType]) -> None:
        """QuantizeLinear / DequantizeLinear take float16 / bfloat16 from opset 19: the compile
        converts such a model first (compiler._needs_opset_21), before any pass holds its nodes."""
        if opset_version(model) < 19 and not types <= {ir.DataType.FLOAT}:
            raise RuntimeError(f"{'/'.join(sorted(map(type_name, types)))} linears at opset "
                               f"{opset_version(model)}: ConvertOpset(21) did not run")


def weight_only_block(config, bits: int) -> int:
    """Weight-only int4 gets blocks of 32 along K unless --weight-block says otherwise: MatMulNBits
    runs blocks anyway (a per-channel scale is repeated per block), so they cost no time."""
    return config.weight_block or (32 if bits == 4 else 0)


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
