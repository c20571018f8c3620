"""Fold views of packed constants into the weights and biases they give a linear, exact.

A packed weight read in parts, e.g. torch's `nn.MultiheadAttention` cross-attention

    W_q, W_kv = Split(in_proj_weight, [E, 2E]);   q = x W_q^T,  kv = m W_kv^T

(likewise a Slice/Gather/Reshape/Squeeze/Unsqueeze of a constant), is not a linear of a constant
weight until the view is computed: every such view whose inputs are all constant and whose output
reaches a MatMul/Gemm weight or bias (through casts, Transpose and further views) becomes an
initializer of its own. The tensors are the view's own values (computed by ONNX's reference
evaluator), so the graph computes the same numbers; a packed constant no longer read is removed by
the pipeline's unused-node cleanup. Transpose and Cast of a whole weight are not folded: a weight
shared by unrolled steps through one Transpose stays one stored tensor.
"""

from __future__ import annotations

import numpy as np
import onnx
import onnx.reference
import onnx_ir as ir

from qvla_compiler.ir import graph as g
from qvla_compiler.ir import ops
from qvla_compiler.ir.build import unique_name

# Ops passed between a folded view and the linear that reads it (not folded themselves).
_PASS_OPS = ops.WEIGHT_PASS_OPS | {"Transpose"}


def _reads_as_weight(value: ir.Value, node: ir.Node) -> bool:
    """`value` is a MatMul/Gemm weight (or Gemm bias), or the other operand of an Add after one."""
    index = next(i for i, v in enumerate(node.inputs) if v is value)
    if node.op_type in ("MatMul", "Gemm"):
        return index >= 1
    return node.op_type == "Add" and any(g.producer(v) is not None and g.producer(v).op_type in ("MatMul", "Gemm")
                                         for v in node.inputs if v is not value)


def feeds_a_linear(node: ir.Node) -> bool:
    walk = g.walk_forward(node.outputs, lambda n: n.op_type in _PASS_OPS | ops.WEIGHT_VIEW_OPS,
                          lambda n: n.op_type in ("MatMul", "Gemm", "Add"), max_depth=8)
    return any(_reads_as_weight(v, n) for n in walk.hits for v in n.inputs if v in walk.reached)


class FoldWeightViews(ir.passes.InPlacePass):
    """Replace constant views that feed a linear's weight or bias with initializers."""

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        graph = model.graph
        opset = model.opset_imports.get("", 18)
        known: dict[ir.Value, np.ndarray] = {}
        modified = False
        for node in list(graph):
            if node.op_type not in ops.WEIGHT_VIEW_OPS or node.domain not in ("", "ai.onnx") or not feeds_a_linear(node):
                continue
            inputs = [None if v is None else _constant_array(v, known, opset) for v in node.inputs]
            if any(a is None for v, a in zip(node.inputs, inputs) if v is not None):
                continue
            for k, (out, array) in enumerate(zip(node.outputs, _evaluate(node, inputs, opset))):
                name = unique_name(graph, f"{_root_name(node.inputs[0])}.{node.op_type.lower()}{k}")
                tensor = ir.tensor(array, name=name)
                folded = ir.Value(name=name, shape=tensor.shape, type=ir.TensorType(tensor.dtype), const_value=tensor)
                graph.register_initializer(folded)
                out.replace_all_uses_with(folded)
                known[folded] = array
            graph.remove(node, safe=True)
            modified = True
        return ir.passes.PassResult(model, modified)


def _constant_array(value: ir.Value, known: dict, opset: int) -> np.ndarray | None:
    """The value's array when it is a constant, or a cast/transpose of one (computed)."""
    if value in known:
        return known[value]
    tensor = g.constant_tensor(value)
    if tensor is not None:
        return tensor.numpy()
    node = value.producer()
    if node is None or node.op_type not in _PASS_OPS or node.domain not in ("", "ai.onnx"):
        return None
    inputs = [None if v is None else _constant_array(v, known, opset) for v in node.inputs]
    if any(a is None for v, a in zip(node.inputs, inputs) if v is not None):
        return None
    known[value] = _evaluate(node, inputs, opset)[list(node.outputs).index(value)]
    return known[value]


def _evaluate(node: ir.Node, arrays: list[np.ndarray | None], opset: int) -> list[np.ndarray]:
    proto = ir.serde.serialize_node(node)
    names = [f"in{i}" if a is not None else "" for i, a in enumerate(arrays)]
    outs = [f"out{i}" for i in range(len(node.outputs))]
    proto.ClearField("input"), proto.ClearField("output")
    proto.input.extend(names), proto.output.extend(outs)
    graph = onnx.helper.make_graph(
        [proto], "view",
        [onnx.helper.make_tensor_value_info(n, onnx.helper.np_dtype_to_tensor_dtype(a.dtype), a.shape)
         for n, a in zip(names, arrays) if a is not None],
        [onnx.helper.make_empty_tensor_value_info(o) for o in outs])
    session = onnx.reference.ReferenceEvaluator(onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", opset)]))
    return [np.asarray(a) for a in session.run(None, {n: a for n, a in zip(names, arrays) if a is not None})]


def _root_name(value: ir.Value) -> str:
    while (node := value.producer()) is not None and node.inputs and node.inputs[0] is not None:
        value = node.inputs[0]
    return value.name or "weight"
