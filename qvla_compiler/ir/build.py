"""Small builders shared by the passes: named constants and clean-up of dead producers."""

from __future__ import annotations

import numpy as np
import onnx_ir as ir


def unique_name(graph: ir.Graph, base: str) -> str:
    taken = graph.meta.setdefault("qvla.names", None)
    if taken is None:
        taken = {v.name for v in graph.initializers.values()}
        taken |= {v.name for n in graph for v in (*n.inputs, *n.outputs) if v is not None}
        taken |= {v.name for v in graph.inputs}
        graph.meta["qvla.names"] = taken
    name, i = base, 1
    while name in taken:
        name, i = f"{base}_{i}", i + 1
    taken.add(name)
    return name


def add_initializer(graph: ir.Graph, base: str, array: np.ndarray, dtype: ir.DataType | None = None) -> ir.Value:
    """Register `array` (stored as `dtype`, e.g. INT4, when given) under a fresh name."""
    name = unique_name(graph, base)
    tensor = ir.Tensor(np.asarray(array, order="C"), dtype=dtype, name=name)  # ascontiguousarray makes 0-d 1-d
    value = ir.Value(name=name, shape=ir.Shape(array.shape), type=ir.TensorType(tensor.dtype), const_value=tensor)
    graph.register_initializer(value)
    return value


def remove_dead(graph: ir.Graph, value: ir.Value | None) -> None:
    """Drop `value`'s producer (recursively) or initializer once nothing uses it."""
    if value is None or value.uses() or value.is_graph_output() or value.is_graph_input():
        return
    if value.is_initializer():
        graph.initializers.pop(value.name)
        return
    node = value.producer()
    if node is None or any(o.uses() or o.is_graph_output() for o in node.outputs):
        return
    inputs = list(node.inputs)
    graph.remove(node, safe=True)
    for v in dict.fromkeys(inputs):
        remove_dead(graph, v)


def trim_optional(inputs: list) -> list:
    """Drop trailing missing optional inputs (None) of a node's input list."""
    while inputs and inputs[-1] is None:
        inputs = inputs[:-1]
    return inputs


def opset_version(model: ir.Model) -> int:
    return model.opset_imports.get("", 1)
