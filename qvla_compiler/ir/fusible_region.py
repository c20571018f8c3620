"""The part of a graph ONNX Runtime's fusions can touch, and the rest held out of them.

onnxscript's `optimize_for_ort` (passes/fuse_ort_kernels.py) costs CPU time per node however little
of the graph its rules can match. Its fusions are local: each pattern is a few to a dozen nodes around
an op no plain elementwise chain has (ReduceMean, Pow, Erf, Softmax, MatMul, Slice/Concat/Neg,
Sin/Cos, Transpose, Gemm), and a later fusion grows only from an earlier one's node.

`fusible_region(model)` holds out of the fusions the *remainder*: the nodes of a plain elementwise op
(`INERT_OPS`: Add, Mul, Relu, Tanh, ...) farther than `RADIUS` nodes from any other node (counted
along values in either direction, not through constants). No fusion the whole graph would get is
lost; the remainder misses only the optimizer's generic clean-ups and shape inference, exact either
way, and stays as it was. A remainder under `MIN_OUTSIDE` nodes, or any graph with control flow, is
not held out. Inside the block the graph holds the region only (the remainder detached in place, its
values the region reads as graph inputs); on exit the remainder rejoins at its original positions,
one stable topological sort places new nodes, and clashing new names are made unique. Why no fusion
is lost, the rejoin in detail and the cost measured: docs/design-notes.md, *Compile time of the ORT
fusions (issue 34)*.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
from collections import deque

import onnx_ir as ir

# Plain elementwise ops: arithmetic and pointwise activations (default domain). Erf and Pow are not
# here (GELU's fusions grow from them), nor Cast, Where, Sin/Cos or anything structural.
INERT_OPS = frozenset({
    "Add", "Sub", "Mul", "Div", "Neg", "Abs", "Sign", "Reciprocal", "Sqrt", "Exp", "Log",
    "Floor", "Ceil", "Round", "Relu", "LeakyRelu", "PRelu", "Elu", "Selu", "Celu", "Tanh", "Sigmoid",
    "HardSigmoid", "HardSwish", "Softplus", "Softsign", "Mish", "Clip", "Max", "Min", "Mean", "Sum",
})
RADIUS = 64  # nodes; the largest fusion (Attention around MultiHeadAttention around SDPA) spans ~35
MIN_OUTSIDE = 256  # a smaller remainder costs < 0.4 s (1-1.5 ms a node, docs/design-notes.md): optimized with the rest


@dataclasses.dataclass
class Held:
    """What `fusible_region` held out: `nodes` remainder nodes of `total` (0: none)."""

    nodes: int = 0
    total: int = 0

    def note(self) -> str | None:
        if not self.nodes:
            return None
        return (f"{self.nodes} of {self.total} nodes (elementwise, more than {RADIUS} nodes from any norm, GELU, "
                "attention, RoPE, MatMul or shape op: no fusion can include them) were not given to the fusions; "
                "they are as before (no constant folding, clean-up or shape inference there)")


def _is_inert(node: ir.Node) -> bool:
    return node.domain in ("", "ai.onnx") and node.op_type in INERT_OPS


def _is_source(node: ir.Node) -> bool:
    """A node reading nothing (Constant and the like)."""
    return all(v is None for v in node.inputs)


def _constant(value: ir.Value) -> bool:
    producer = value.producer()
    return value.is_initializer() or (producer is None and value.const_value is not None) or (
        producer is not None and _is_source(producer))


def remainder(graph: ir.Graph, radius: int | None = None) -> list[ir.Node]:
    """The nodes held out of the fusions (module docstring), in graph order; linear in the graph."""
    radius = RADIUS if radius is None else radius
    nodes = list(graph)
    members = set(nodes)
    distance: dict[ir.Node, int] = {}
    queue: deque[ir.Node] = deque()
    for node in nodes:
        if not _is_source(node) and not _is_inert(node):
            distance[node] = 0
            queue.append(node)
    expanded: set[ir.Value] = set()
    while queue:
        node = queue.popleft()
        d = distance[node]
        if d >= radius:
            continue
        for value in itertools.chain(node.inputs, node.outputs):
            if value is None or value in expanded or _constant(value):
                continue
            expanded.add(value)  # first reached at its least distance (breadth first): expanded once
            producer = value.producer()
            neighbours = [use.node for use in value.uses()]
            if producer is not None:
                neighbours.append(producer)
            for other in neighbours:
                if other in members and other not in distance:
                    distance[other] = d + 1
                    queue.append(other)
    held = {n for n in nodes if n not in distance and not _is_source(n)}
    # a constant goes with its readers when all of them are held out, else it stays in the region
    for node in nodes:
        if _is_source(node):
            readers = [use.node for v in node.outputs for use in v.uses()]
            if readers and all(r in held for r in readers) and not any(v.is_graph_output() for v in node.outputs):
                held.add(node)
    return [n for n in nodes if n in held]


def _has_subgraphs(graph: ir.Graph) -> bool:
    return any(attr.type in (ir.AttributeType.GRAPH, ir.AttributeType.GRAPHS)
               for node in graph for attr in node.attributes.values())


@contextlib.contextmanager
def fusible_region(model: ir.Model, radius: int | None = None, min_outside: int | None = None):
    """Inside the block `model.graph` is the region the fusions can touch (module docstring); yields
    a `Held` saying how many nodes were held out (0: the whole graph, unchanged)."""
    min_outside = MIN_OUTSIDE if min_outside is None else min_outside
    graph = model.graph
    total = len(graph)
    held_nodes = [] if _has_subgraphs(graph) else remainder(graph, radius)
    if len(held_nodes) < min_outside:
        yield Held(0, total)
        return
    held = set(held_nodes)
    position = {n: i for i, n in enumerate(graph)}
    original_values = {v for n in position for v in n.outputs} | set(graph.initializers.values())
    # remainder values the region reads: graph inputs meanwhile
    proxies: dict[ir.Value, ir.Value] = {}
    for node in graph:
        if node in held:
            continue
        for index, value in enumerate(node.inputs):
            if value is None or value.producer() not in held:
                continue
            if value not in proxies:
                proxies[value] = ir.Value(name=value.name, shape=None if value.shape is None else value.shape.copy(),
                                          type=value.type, const_value=value.const_value)
            node.replace_input_with(index, proxies[value])
    outputs = list(graph.outputs)
    set_aside = [(i, v) for i, v in enumerate(outputs) if v.producer() in held]
    for _, value in reversed(set_aside):
        graph.outputs.pop(_index(graph.outputs, value))
    graph.remove(held_nodes)  # not `safe`: their inputs and uses stay
    graph.inputs.extend(proxies.values())
    proxy_set = set(proxies.values())
    try:
        yield Held(len(held_nodes), total)
    finally:
        kept = [v for v in graph.inputs if v not in proxy_set]
        while graph.inputs:
            graph.inputs.pop()
        graph.inputs.extend(kept)
        for value, proxy in proxies.items():
            ir.convenience.replace_all_uses_with(proxy, value)
        for i, value in set_aside:
            graph.outputs.insert(i, value)
        _rejoin(graph, held_nodes, position)
        _unique_names(graph, held_nodes, position, original_values)


def _index(values, value) -> int:
    return next(i for i, v in enumerate(values) if v is value)


def _rejoin(graph: ir.Graph, held_nodes: list[ir.Node], position: dict[ir.Node, int]) -> None:
    """The remainder back among the region's nodes by original position; a node the fusions added
    goes after the region node before it. Then one stable topological sort."""
    keyed = []
    last = -1
    for order, node in enumerate(graph):
        last = position.get(node, last)
        keyed.append((last, 1, order, node))
    keyed.extend((position[n], 0, i, n) for i, n in enumerate(held_nodes))
    keyed.sort(key=lambda k: k[:3])
    region = list(graph)
    graph.remove(region)  # not `safe`: every input and use stays
    graph.extend(k[3] for k in keyed)
    graph.sort()


def _unique_names(graph: ir.Graph, held_nodes: list[ir.Node], original: dict[ir.Node, int],
                  original_values: set[ir.Value]) -> None:
    """A node, value or initializer the fusions added whose name the remainder already has gets a
    suffix: the region's name generators saw the region's names only (unique among themselves)."""
    held_values = {v.name for n in held_nodes for v in n.outputs if v.name}
    held_names = {n.name for n in held_nodes if n.name}
    if not held_values and not held_names:
        return
    taken_values = set(held_values) | {v.name for v in itertools.chain(graph.inputs, graph.initializers.values()) if v.name}
    taken_nodes = set(held_names)
    for node in graph:
        taken_nodes.add(node.name)
        taken_values.update(v.name for v in node.outputs if v.name)
    for value in list(graph.initializers.values()):
        if value not in original_values and value.name in held_values:
            value.name = _fresh(value.name, taken_values)
    for node in graph:
        if node in original:
            continue
        if node.name in held_names:
            node.name = _fresh(node.name, taken_nodes)
        for value in node.outputs:
            if value.name in held_values and value not in original_values:
                value.name = _fresh(value.name, taken_values)


def _fresh(name: str, taken: set[str]) -> str:
    for i in itertools.count(1):
        candidate = f"{name}__{i}"
        if candidate not in taken:
            taken.add(candidate)
            return candidate
    raise AssertionError  # unreachable
