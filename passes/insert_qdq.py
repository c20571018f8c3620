"""Insert canonical QDQ on the selected linears.

For a linear y = x @ W (+ b) the pass writes

    W_q, s_w     = integer weight and its scale(s)          (computed before the pass)
    x_dq         = DequantizeLinear(QuantizeLinear(x, s_x, 0), s_x, 0)     int8/int4 symmetric
    y            = MatMul(x_dq, DequantizeLinear(W_q, s_w)) (+ b)

so the float value of every quantized linear is exactly x_dq @ (s_w * W_q). Gemm linears are first
rewritten as MatMul(+Add), the form every runtime's QDQ fusion recognises. Weights shared by several
MatMuls (one per unrolled denoising step) get one DequantizeLinear; inputs shared by several
linears with the same activation scale (q/k/v reading one norm output) get one Q/DQ pair.
Weight-only schemes (activation bits None) skip the activation pair.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.ir.build import add_initializer, remove_dead
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.core.quant_math import QuantizedWeight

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
                node = gemm_to_matmul(graph, plan.layer)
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


def gemm_to_matmul(graph: ir.Graph, layer: LinearLayer) -> ir.Node:
    """Rewrite Gemm(A, B, C) as MatMul(A, B') (+ Add C) in place; B' is B transposed if transB."""
    gemm = layer.node
    attrs = {k: a.value for k, a in gemm.attributes.items()}
    if attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0:
        raise ValueError(f"Gemm {gemm.name} with transA/alpha/beta is not a plain linear")
    a, b = gemm.inputs[0], gemm.inputs[1]
    c = gemm.inputs[2] if len(gemm.inputs) > 2 else None
    if attrs.get("transB", 0):
        b = ir.node("Transpose", [b], {"perm": [1, 0]}, graph=None).outputs[0]
        graph.insert_before(gemm, b.producer())
    matmul = ir.node("MatMul", [a, b], name=gemm.name, metadata_props=dict(gemm.metadata_props))
    graph.insert_before(gemm, matmul)
    out = matmul.outputs[0]
    if c is not None:
        add = ir.node("Add", [out, c], name=f"{gemm.name}_bias")
        graph.insert_before(gemm, add)
        layer.bias_add = add
        out = add.outputs[0]
    old = gemm.outputs[0]
    out.type, out.shape = old.type, old.shape
    old.replace_all_uses_with(out, replace_graph_outputs=True)
    name, old.name = old.name, None
    out.name = name
    graph.remove(gemm, safe=True)
    layer.node = matmul
    return matmul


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
