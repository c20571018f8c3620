"""Insert canonical QDQ on the selected linears.

For a linear y = x @ W (+ b) the pass writes

    W_q, s_w     = integer weight and its scale(s)          (computed before the pass)
    x_dq         = DequantizeLinear(QuantizeLinear(x, s_x, 0), s_x, 0)     int8/int4 symmetric
    y            = MatMul(x_dq, DequantizeLinear(W_q, s_w)) (+ b)

so the float value of every quantized linear is exactly x_dq @ (s_w * W_q). Gemm linears are first
rewritten as MatMul(+Add) (passes/split_gemm.py), the form every runtime's QDQ fusion recognises. Weights shared by several
MatMuls (one per unrolled denoising step) get one DequantizeLinear; inputs shared by several
linears with the same activation scale (q/k/v reading one norm output) get one Q/DQ pair.
Weight-only schemes (activation bits None) skip the activation pair.

On a compile (QuantizeLinears) each stored weight is rounded once, to nearest on the symmetric
grid with the MSE-searched clip of core.quant_math.quantize_weight, and every step copy reading it
shares that one QuantizedWeight; activation scales come from CalibrateActivations.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.quant_math import QuantizedWeight, quantize_weight
from qvla_compiler.ir.build import add_initializer, remove_dead
from qvla_compiler.ir.context import CompileContext
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.passes.split_gemm import split_gemm

_INT_TYPES = {4: ir.DataType.INT4, 8: ir.DataType.INT8}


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


def _dequantized_weight(graph: ir.Graph, node: ir.Node, plan: LinearQuantPlan) -> ir.Value:
    qw = plan.weight
    base = plan.layer.weight.name or node.name
    q = add_initializer(graph, f"{base}_q{qw.bits}", qw.q, _INT_TYPES[qw.bits])
    scale = add_initializer(graph, f"{base}_scale", qw.scale)
    attrs = {"axis": 1} if qw.block == 0 else {"axis": 0, "block_size": qw.block}
    dq = ir.node("DequantizeLinear", [q, scale], attrs, name=f"{base}_dq")
    graph.insert_before(graph.node(0), dq)  # reads constants only: valid anywhere, first is simplest
    return dq.outputs[0]


def _fake_quant(graph: ir.Graph, node: ir.Node, x: ir.Value, scale: float, bits: int) -> ir.Value:
    base = x.name or node.name
    s = add_initializer(graph, f"{base}_act_scale", np.array(scale, np.float32))
    zp = add_initializer(graph, f"{base}_act_zp", np.array(0, np.int8), _INT_TYPES[bits])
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

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        ctx, config = self.context, self.context.config
        quantized: dict[str, QuantizedWeight] = {}
        plans = []
        for layer in ctx.selected:
            key = layer.weight_key
            if key not in quantized:
                w = layer.weight.const_value.numpy().astype(np.float32)
                quantized[key] = quantize_weight(w.T if layer.transposed else w, config.weight_bits,
                                                 config.weight_block, config.clip_divisors, config.weight_qmax)
            plans.append(LinearQuantPlan(layer, quantized[key], ctx.act_scales.get(layer.node.name), config.act_bits))
        return InsertQdqPass(plans)(model)
