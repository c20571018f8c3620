"""Generic graph-walking helpers on onnx_ir graphs, shared by the passes.

Everything here reads the graph and never changes it. Conventions:
- a value is *constant* when it is an initializer that is not also a graph input, or the output
  of a Constant node;
- walks are breadth-first over producer (backward) or consumer (forward) edges, guided by two
  predicates on nodes: `stop` (record the node as a hit, do not go further) and `through` (keep
  walking past it); any other node ends that branch and its value is recorded as `blocked`;
- data dependence (`reachability`) does not flow through Shape/Size: a value computed from a
  tensor's shape alone does not depend on the tensor's contents.
"""

from __future__ import annotations

import ast
import dataclasses
import re
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence

import onnx_ir as ir

from qvla_compiler.ir.ops import ELEMENTWISE_AFFINE_OPS, SHAPE_ONLY_OPS, WEIGHT_PASS_OPS


# Ops whose inputs after the first are shapes, axes, indices or bounds, not data.
_FIRST_INPUT_DATA_OPS = frozenset({"CastLike", "Reshape", "Expand", "Tile", "Slice", "Split", "Unsqueeze", "Squeeze", "Pad",
                                   "Clip", "Resize", "ReduceMean", "ReduceSum", "ReduceMax", "ReduceMin",
                                   "LayerNormalization", "SimplifiedLayerNormalization", "RMSNormalization"})
# Ops writing `updates` (input 2) into `data` (input 0) at `indices` (input 1).
_SCATTER_OPS = frozenset({"ScatterND", "ScatterElements"})

NodePredicate = Callable[[ir.Node], bool]


def data_inputs(node: ir.Node) -> list[ir.Value]:
    """The inputs carrying data (not shapes/axes/bounds/norm affine), None entries dropped."""
    if node.op_type in _FIRST_INPUT_DATA_OPS:
        values = node.inputs[:1]
    elif node.op_type == "Where":
        values = node.inputs[1:3]
    elif node.op_type in _SCATTER_OPS:  # data and updates; the indices are positions
        values = (node.inputs[0], node.inputs[2]) if len(node.inputs) > 2 else node.inputs[:1]
    elif node.op_type == "ConstantOfShape":
        values = ()
    else:
        values = node.inputs
    return [v for v in values if v is not None]


def producer(value: ir.Value | None) -> ir.Node | None:
    return None if value is None else value.producer()


def consumers(value: ir.Value) -> list[ir.Node]:
    """Distinct nodes that read `value`, in first-use order."""
    seen: dict[int, ir.Node] = {}
    for use in value.uses():
        seen.setdefault(id(use.node), use.node)
    return list(seen.values())


def is_graph_input(value: ir.Value) -> bool:
    graph = value.graph
    return graph is not None and value in graph.inputs


def constant_tensor(value: ir.Value | None) -> ir.TensorProtocol | None:
    """The tensor of an initializer (not overridable as an input) or of a Constant node output."""
    if value is None:
        return None
    if value.const_value is not None and value.producer() is None:
        return None if is_graph_input(value) else value.const_value
    node = value.producer()
    if node is not None and node.op_type == "Constant" and node.domain in ("", "ai.onnx"):
        attr = node.attributes.get("value")
        return attr.as_tensor() if attr is not None else None
    return None


def is_constant(value: ir.Value | None) -> bool:
    return constant_tensor(value) is not None


def is_cast_constant(value: ir.Value | None) -> bool:
    """A constant, or one behind Identity/Cast/CastLike (a bias cast to the compute type, as
    TorchScript's bfloat16/float16 exports write it)."""
    while value is not None and not is_constant(value):
        node = value.producer()
        if node is None or node.op_type not in WEIGHT_PASS_OPS:
            return False
        value = node.inputs[0]
    return value is not None


def is_initializer_constant(value: ir.Value | None) -> bool:
    """A constant stored as an initializer (not a Constant node's output), so a fold can rewrite
    its tensor in place."""
    return is_constant(value) and value.producer() is None


def is_scalar_constant(value: ir.Value | None) -> bool:
    tensor = constant_tensor(value)
    return tensor is not None and tensor.size == 1


@dataclasses.dataclass(frozen=True)
class WeightSource:
    """Where a MatMul/Gemm B operand comes from: a constant, maybe behind one Transpose."""

    constant: ir.Value
    tensor: ir.TensorProtocol
    transpose: ir.Node | None


def trace_weight(value: ir.Value | None) -> WeightSource | None:
    """Follow `value` back through Identity/Cast and at most one last-two-axes Transpose to a
    rank-2 constant; None if it is an activation (or anything else)."""
    transpose = None
    while value is not None:
        tensor = constant_tensor(value)
        if tensor is not None:
            return WeightSource(value, tensor, transpose) if len(tensor.shape) == 2 else None
        node = value.producer()
        if node is None:
            return None
        if node.op_type == "Transpose" and transpose is None:
            perm = node.attributes.get("perm")
            if perm is not None and list(perm.as_ints()) != [1, 0]:
                return None
            transpose = node
        elif node.op_type not in WEIGHT_PASS_OPS:
            return None
        value = node.inputs[0]
    return None


def following_bias(value: ir.Value, channels: int) -> tuple[ir.Value | None, ir.Node | None]:
    """(bias, Add) when `value` is read only by an Add whose other operand is a constant of
    `channels` elements along the last axis (a MatMul's bias); else (None, None)."""
    users = consumers(value)
    if len(users) != 1 or users[0].op_type != "Add" or len(users[0].inputs) != 2:
        return None, None
    other = [v for v in users[0].inputs if v is not value]
    tensor = constant_tensor(other[0]) if len(other) == 1 else None
    if tensor is None or tensor.size != channels or not tensor.shape or tensor.shape[-1] != channels:
        return None, None
    return other[0], users[0]


@dataclasses.dataclass
class Walk:
    """Result of a walk: nodes it stopped at, nodes it passed, values where it was blocked."""

    hits: list[ir.Node]
    passed: list[ir.Node]
    blocked: list[ir.Value]
    reached: set[ir.Value]


def walk_back(starts: Iterable[ir.Value | None], through: NodePredicate, stop: NodePredicate,
              max_depth: int = 64) -> Walk:
    """Walk producers from `starts`. Constants and graph inputs end a branch silently
    (graph inputs are recorded as blocked)."""
    walk = Walk([], [], [], set())
    seen: set[int] = set()
    frontier = deque((v, 0) for v in starts if v is not None)
    while frontier:
        value, depth = frontier.popleft()
        if value in walk.reached:
            continue
        walk.reached.add(value)
        if is_constant(value):
            continue
        node = value.producer()
        if node is None or id(node) in seen:
            if node is None:
                walk.blocked.append(value)
            continue
        seen.add(id(node))
        if stop(node):
            walk.hits.append(node)
        elif through(node) and depth < max_depth:
            walk.passed.append(node)
            frontier.extend((v, depth + 1) for v in data_inputs(node))
        else:
            walk.blocked.append(value)
    return walk


def walk_forward(starts: Iterable[ir.Value], through: NodePredicate, stop: NodePredicate,
                 max_depth: int = 64) -> Walk:
    """Walk consumers from `starts` (graph outputs end a branch)."""
    walk = Walk([], [], [], set())
    seen: set[int] = set()
    frontier = deque((v, 0) for v in starts)
    while frontier:
        value, depth = frontier.popleft()
        if value in walk.reached:
            continue
        walk.reached.add(value)
        for node in consumers(value):
            if id(node) in seen:
                continue
            seen.add(id(node))
            if stop(node):
                walk.hits.append(node)
            elif through(node) and depth < max_depth:
                walk.passed.append(node)
                frontier.extend((v, depth + 1) for v in node.outputs)
            else:
                walk.blocked.append(value)
    return walk


def reachability(graph: ir.Graph, seeds: Mapping[ir.Value, int]) -> dict[ir.Value, int]:
    """Bitmask per value: OR of the seed bits its contents depend on through data inputs (graph
    order is topological). Shape/Size outputs depend on nothing."""
    masks: dict[ir.Value, int] = dict(seeds)
    for node in graph:
        if node.op_type in SHAPE_ONLY_OPS:
            continue
        mask = 0
        for value in data_inputs(node):
            mask |= masks.get(value, 0)
        if mask:
            for out in node.outputs:
                masks[out] = masks.get(out, 0) | mask
    return masks


IMAGE_BIT, TOKENS_BIT, CHAIN_SHIFT = 1, 2, 2  # input_dependence's bits: x_i of the Euler chain is bit 2 + i


def input_dependence(graph: ir.Graph, inputs: PolicyInputs) -> dict[ir.Value, int]:
    """Bitmask per value of the policy inputs its contents depend on (`reachability`): IMAGE_BIT
    images, TOKENS_BIT tokens, bit CHAIN_SHIFT + i the Euler chain's x_i (so `mask >> CHAIN_SHIFT`
    is the action head's steps)."""
    seeds = {v: IMAGE_BIT for v in inputs.images} | {v: TOKENS_BIT for v in inputs.tokens}
    seeds.update({x: 1 << (CHAIN_SHIFT + i) for i, x in enumerate(inputs.chain)})
    return reachability(graph, seeds)


def euler_chain(graph: ir.Graph, noise: ir.Value | None = None) -> list[ir.Value]:
    """[x_0, x_1, ..., x_N] for an unrolled integrator x_{i+1} = x_i +/- c * v_i ending at a
    graph output and starting at a graph input (`noise` when given); [] when there is none.
    Between the updates (and before the first, after the last) the walk passes elementwise maps
    of one tensor and constants: casts, Clip, and Add/Sub/Mul/Div with a constant operand (the
    de-normalisation x * std + mean of the output, a clamp, a normalised noise). An update never
    has a constant operand, so the two cannot be confused."""
    for output in graph.outputs:
        chain = [output]
        value = _through_constant_maps(output)
        while (node := value.producer()) is not None and node.op_type in ("Add", "Sub"):
            is_update = [_is_scaled(v) for v in node.inputs]
            if node.op_type == "Sub":
                is_update[0] = False
            if sum(is_update) != 1:
                break
            chain.append(node.inputs[is_update.index(False)])
            value = _through_constant_maps(chain[-1])
        chain[-1] = value
        if len(chain) >= 2 and is_graph_input(value) and (noise is None or value is noise):
            return chain[::-1]
    return []


def _through_constant_maps(value: ir.Value) -> ir.Value:
    """Back from `value` through casts, Clip, and binary elementwise ops with one constant operand."""
    while (node := value.producer()) is not None:
        if node.op_type in WEIGHT_PASS_OPS or node.op_type == "Clip":
            value = node.inputs[0]
        elif node.op_type in ELEMENTWISE_AFFINE_OPS and len(node.inputs) == 2 and \
                [is_cast_constant(v) for v in node.inputs].count(True) == 1:
            value = next(v for v in node.inputs if not is_cast_constant(v))
        else:
            break
    return value


_FLOATS = frozenset({ir.DataType.FLOAT, ir.DataType.FLOAT16, ir.DataType.BFLOAT16, ir.DataType.DOUBLE})
_INTS = frozenset({ir.DataType.INT64, ir.DataType.INT32, ir.DataType.INT16, ir.DataType.INT8,
                   ir.DataType.UINT64, ir.DataType.UINT32, ir.DataType.UINT16, ir.DataType.UINT8})
_INDEX_PATH_OPS = frozenset({"Cast", "Identity", "Reshape", "Unsqueeze", "Squeeze", "Flatten", "Concat", "Slice",
                             "Add", "Sub", "Mul", "Clip"})


@dataclasses.dataclass
class PolicyInputs:
    """A policy graph's inputs by kind; chain = [x_0 = noise, x_1, ..., x_N] of the integrator
    (just [noise] when no Euler chain is found, [] when there is no noise input)."""

    images: list[ir.Value]
    tokens: list[ir.Value]
    chain: list[ir.Value]


def policy_inputs(graph: ir.Graph, noise_input: str | None = None) -> PolicyInputs:
    """images: float rank-4/5 inputs; tokens: integer inputs that reach a Gather's indices;
    noise: `noise_input` if named, else the start of the Euler chain to an output, else the one
    other float input shaped like an output (a denoise step maps x_t to a velocity of x_t's
    shape), provided the graph is conditioned: it has images, tokens or any other input (a
    graph of one input is not told apart from a plain residual block)."""
    images = [v for v in graph.inputs if v.dtype in _FLOATS and v.shape is not None and len(v.shape) in (4, 5)]
    tokens = []
    for value in graph.inputs:
        if value.dtype in _INTS:
            walk = walk_forward([value], lambda n: n.op_type in _INDEX_PATH_OPS, lambda n: n.op_type == "Gather", 4)
            if any(n.inputs[1] in walk.reached for n in walk.hits):
                tokens.append(value)
    noise = None
    if noise_input is not None:
        noise = next((v for v in graph.inputs if v.name == noise_input), None)
        if noise is None:
            names = ", ".join(str(v.name) for v in graph.inputs)
            raise ValueError(f"noise input {noise_input!r} is not a graph input (inputs: {names})")
    chain = euler_chain(graph, noise)
    fed = [v for v in graph.inputs if v.name not in graph.initializers]
    if not chain and noise is None and (images or tokens or len(fed) > 1):
        same = [v for v in fed if v.dtype in _FLOATS and v not in images
                and any(same_shape(v, out) for out in graph.outputs)]
        noise = same[0] if len(same) == 1 else None
    return PolicyInputs(images, tokens, chain or ([noise] if noise is not None else []))


def _is_scaled(value: ir.Value | None) -> bool:
    """value = c * v or v / c with a scalar constant c (the dt * velocity of an Euler step)."""
    node = producer(value)
    if node is None or node.op_type not in ("Mul", "Div"):
        return False
    if node.op_type == "Div":
        return is_scalar_constant(node.inputs[1])
    return any(is_scalar_constant(v) for v in node.inputs)


def same_shape(a: ir.Value, b: ir.Value) -> bool:
    """Equal known shapes (symbolic dims compare by name)."""
    if a.shape is None or b.shape is None or len(a.shape) != len(b.shape):
        return False
    return all(str(x) == str(y) for x, y in zip(a.shape, b.shape))


_DEDUP_SUFFIX = re.compile(r"^(.*)_(\d+)$")


def scope_namer(graph: ir.Graph) -> Callable[[ir.Node], str | None]:
    """Module path of a node: from the dynamo exporter's pkg.torch.onnx.name_scopes, else from
    a legacy exporter node name '/llm/layers.0/attn/q_proj_1/MatMul'. The legacy exporter marks
    repeated calls of a module by a _N suffix; it is dropped when the unsuffixed scope exists."""
    prefixes: set[tuple[str, ...]] = set()
    for node in graph:
        parts = _legacy_parts(node.name)
        prefixes.update(tuple(parts[:i]) for i in range(1, len(parts)))

    def name(node: ir.Node) -> str | None:
        scopes = node.metadata_props.get("pkg.torch.onnx.name_scopes")
        if scopes:
            names = [s for s in ast.literal_eval(scopes) if s]
            return names[-2] if len(names) >= 2 else None
        parts = _legacy_parts(node.name)[:-1]
        out: list[str] = []
        for part in parts:
            match = _DEDUP_SUFFIX.match(part)
            if match and tuple(out) + (match.group(1),) in prefixes:
                part = match.group(1)
            out.append(part)
        return ".".join(out) or None

    return name


def _legacy_parts(name: str | None) -> Sequence[str]:
    return name.strip("/").split("/") if name and name.startswith("/") else ()
