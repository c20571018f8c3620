"""Gemm(A, B, C) -> MatMul(A, B') + Add(C) on the selected linears, exact in float.

    Gemm(A, B, C; transB) = A B^T + C   ->   MatMul(A, Transpose(B)) + C     (B' = B without transB)

QDQ fusions (ORT's, OpenVINO's) match MatMul with a DequantizeLinear weight; a Gemm with one is
left float. The MatMul keeps the Gemm's name and metadata and the final output keeps its tensor
name, so the report and the census find the linear as before. transA, alpha != 1 or beta != 1 are
not a plain linear (the roles pass does not call them linears). Only the selected linears are
rewritten: the others keep ORT's fused Gemm. This runs after the float statistics are measured
(the teacher sees the graph as exported) and updates the compile's `Roles` (the MatMul the Gemm became).
Written on the IR rather than as an onnxscript rewrite rule: the rule would name the new nodes
itself, and the report and census key each linear by its node name.
"""

from __future__ import annotations

import dataclasses

import onnx_ir as ir

from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.results import CompilePass, Roles, Selection


def split_gemm(graph: ir.Graph, layer: LinearLayer) -> LinearLayer:
    """Rewrite Gemm(A, B, C) as MatMul(A, B') (+ Add C) in place; B' is B transposed if transB.
    Returns the linear as it now is (the given one is not changed)."""
    gemm = layer.node
    attrs = {k: a.value for k, a in gemm.attributes.items()}
    if attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0:
        raise ValueError(f"Gemm {gemm.name} with transA/alpha/beta is not a plain linear")
    a, b = gemm.inputs[0], gemm.inputs[1]
    c = gemm.inputs[2] if len(gemm.inputs) > 2 else None
    bias_add = None
    if attrs.get("transB", 0):
        b = ir.node("Transpose", [b], {"perm": [1, 0]}, graph=None).outputs[0]
        graph.insert_before(gemm, b.producer())
    matmul = ir.node("MatMul", [a, b], name=gemm.name, metadata_props=dict(gemm.metadata_props))
    graph.insert_before(gemm, matmul)
    out = matmul.outputs[0]
    if c is not None:
        add = ir.node("Add", [out, c], name=f"{gemm.name}_bias")
        graph.insert_before(gemm, add)
        bias_add = add
        out = add.outputs[0]
    old = gemm.outputs[0]
    out.type, out.shape = old.type, old.shape
    old.replace_all_uses_with(out, replace_graph_outputs=True)
    name, old.name = old.name, None
    out.name = name
    graph.remove(gemm, safe=True)
    return dataclasses.replace(layer, node=matmul, bias_add=bias_add)


class SplitGemm(CompilePass):
    reads = (Roles, Selection)
    writes = (Roles,)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        roles = self.results[Roles]
        gemms = [l for l in self.results[Selection].weight_quantized if l.node.op_type == "Gemm"]
        for layer in gemms:
            roles.replace(layer, split_gemm(model.graph, layer))
        return ir.passes.PassResult(model, modified=bool(gemms))
