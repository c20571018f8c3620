"""Unroll Loop/Scan and inline If when their bodies hold linears, so every later pass sees them.

Contract (before the roles are found): a Loop, Scan or If of the main graph whose body holds,
at any depth, a linear (what FindLayerRoles calls one: MatMul/Gemm reading a rank-2 constant,
an outer-scope initializer included) is replaced by straight-line copies of its body:
- Loop with a constant trip count 1 <= M <= MAX_STEPS that runs every iteration (no cond input
  or a constant true one; the body's cond_out constant true or its cond_in passed through): copy
  i reads iteration_num = i, cond = true and the carried values copy i-1 wrote; the loop's
  carried outputs are copy M-1's, its scan outputs Concat_i(Unsqueeze(y_i, 0), axis 0);
- Scan with a statically known sequence length L <= MAX_STEPS: copy i reads slice i (Gather
  along each scan axis; L-1-i for a reversed input), scan outputs stacked along their axis;
- If with a constant condition: the branch it takes.
Each copy computes the ops the runtime would run in that iteration, on the same values in the
same order, so the rewrite is exact in float. Constants of the copies are then folded
(onnxscript's folder, never a linear), so a t_i or dt_i computed from i becomes the scalar
constant of the Euler update x_{i+1} = x_i + dt_i * v_i the noise detection reads. Any other
such node raises QvlaInputError (the CLI: one line, exit 2); nodes without linears stay as they are.
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir
import onnx_ir.passes.common  # noqa: F401  (registers ir.passes.common)
import onnxscript.optimizer

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir import graph as g
from qvla_compiler.ir.build import add_initializer, unique_name
from qvla_compiler.passes.find_layer_roles import _as_linear

MAX_STEPS = 64  # iterations unrolled at most
_ADVICE = {"Loop": "export the loop unrolled (a fixed number of steps) or with a constant trip count",
           "Scan": "export the scan unrolled or with a statically known sequence length",
           "If": "export the model with the branch taken (a constant condition)"}


def linears_in(node: ir.Node) -> int:
    """How many linears the node's subgraphs hold, at any depth."""
    return sum(_as_linear(n, None) is not None
               for attr in node.attributes.values() if attr.type in (ir.AttributeType.GRAPH, ir.AttributeType.GRAPHS)
               for body in (attr.as_graphs() if attr.type == ir.AttributeType.GRAPHS else [attr.as_graph()])
               for n in ir.traversal.RecursiveGraphIterator(body))


class InlineControlFlow(ir.passes.InPlacePass):
    """The rewrite of the module doc on every control-flow node of the main graph, to a fixed point."""

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        graph, modified, folded = model.graph, False, False
        self._copied: set[ir.Node] = set()
        while held := {n: k for n in graph if n.op_type in _ADVICE and n.domain in ("", "ai.onnx") and (k := linears_in(n))}:
            why = {n: _why_not(n) for n in held}
            for node in [n for n, reason in why.items() if reason is None]:
                _inline(graph, node, self._copied)
            progress = None in why.values()
            if not progress:  # fold the whole graph once: a trip count or condition computed from constants
                if folded:
                    node = next(iter(held))
                    raise QvlaInputError(
                        f"{node.op_type} {node.name or '(unnamed)'!r} holds {held[node]} linear{'s' * (held[node] != 1)} "
                        f"in its {'branches' if node.op_type == 'If' else 'body'} with {why[node]}: qvla quantizes "
                        f"linears of the main graph only; {_ADVICE[node.op_type]}")
                folded = True
            modified |= progress
            self._fold(model, everywhere=not progress)
        if modified:
            for p in (ir.passes.common.RemoveUnusedNodesPass(), ir.passes.common.DeduplicateHashedInitializersPass(),
                      ir.passes.common.NameFixPass()):
                p(model)
        return ir.passes.PassResult(model, modified)

    def _fold(self, model: ir.Model, everywhere: bool) -> None:
        def should_fold(node: ir.Node) -> bool | None:
            if _as_linear(node, None) is not None:
                return False
            return None if everywhere or node in self._copied else False

        onnxscript.optimizer.fold_constants(model, should_fold=should_fold)


def _why_not(node: ir.Node) -> str | None:
    """Why `node` cannot be inlined; None when it can."""
    if node.op_type == "If":
        return None if g.is_constant(node.inputs[0]) else "a condition computed at run time"
    if node.op_type == "Scan":
        length = _scan_length(node)
        if length is None:
            return "a sequence length not known statically"
        return f"a sequence length of {length} (more than {MAX_STEPS} steps to unroll)" if length > MAX_STEPS else None
    trip, cond = (list(node.inputs) + [None, None])[:2]
    if trip is None:
        return "no trip count (a while loop)"
    if not g.is_constant(trip):
        return "a trip count computed at run time"
    m = _int(trip)
    if not 1 <= m <= MAX_STEPS:
        return f"a trip count of {m} (unrolled: 1 to {MAX_STEPS} steps)"
    if cond is not None:
        if not _is_true(cond):
            return "a loop condition computed at run time or false"
        body = node.attributes["body"].as_graph()
        out = body.outputs[0]
        while (p := out.producer()) is not None and p.op_type == "Identity":
            out = p.inputs[0]
        if out is not body.inputs[1] and not _is_true(out):
            return "a condition the body computes (the loop may stop early)"
    return None


def _int(value: ir.Value) -> int:
    return int(np.asarray(g.constant_tensor(value).numpy()).reshape(()))


def _is_true(value: ir.Value) -> bool:
    tensor = g.constant_tensor(value)
    return tensor is not None and bool(np.asarray(tensor.numpy()).all())


def _scan_length(node: ir.Node) -> int | None:
    n_in = node.attributes["num_scan_inputs"].as_int()
    axes, shape = _ints(node, "scan_input_axes", n_in), node.inputs[-n_in].shape
    dim = shape[axes[0] % len(shape)] if shape is not None and len(shape) else None
    return dim if isinstance(dim, int) else None


def _ints(node: ir.Node, name: str, n: int) -> list[int]:
    attr = node.attributes.get(name)
    return list(attr.as_ints()) if attr is not None else [0] * n


def _inline(graph: ir.Graph, node: ir.Node, copied: set[ir.Node]) -> None:
    """Replace `node` by copies of its body (see the module doc)."""
    nodes: list[ir.Node] = []
    prefix = node.name or node.op_type

    def emit(op: str, inputs, **attrs) -> ir.Value:
        new = ir.node(op, inputs, attrs, name=f"{prefix}/{op}_{len(nodes)}")
        new.outputs[0].name = unique_name(graph, f"{prefix}_{op}")
        nodes.append(new)
        return new.outputs[0]

    def const(base: str, array: np.ndarray) -> ir.Value:
        return add_initializer(graph, f"{prefix}_{base}", array)

    branch = "else_branch" if node.op_type == "If" and not _is_true(node.inputs[0]) else "then_branch"
    body = node.attributes["body" if node.op_type != "If" else branch].as_graph()
    for name in list(body.initializers):  # one shared copy of the body's constants (weights) in the main graph
        value = body.initializers.pop(name)
        value.name = unique_name(graph, name)
        graph.register_initializer(value)
    if node.op_type == "If":
        outputs = _splice(graph, body, [], None, nodes)
    else:
        outputs = _unroll(graph, node, body, emit, const, nodes)
    copied.update(nodes)
    inserted = set(nodes)  # an output the copies did not compute (passed through, or twice) gets its own Identity
    outputs = [v if v.producer() in inserted and v not in outputs[:i] else emit("Identity", [v]) for i, v in enumerate(outputs)]
    ir.convenience.replace_nodes_and_values(graph, node, [node], nodes, list(node.outputs), outputs)


def _unroll(graph: ir.Graph, node: ir.Node, body: ir.Graph, emit, const, nodes: list[ir.Node]) -> list[ir.Value]:
    """The copies of a Loop's or Scan's body, one per iteration; the node's outputs computed by them."""
    loop = node.op_type == "Loop"
    if loop:  # inputs: M, cond, carried; body outputs: cond, carried, scan outputs (stacked on axis 0)
        steps, state = _int(node.inputs[0]), list(node.inputs[2:])
        out_axes, out_dirs = [0] * (len(body.outputs) - 1 - len(state)), None
    else:  # inputs: states, scan inputs; body outputs: states, scan outputs
        steps, n_in = _scan_length(node), node.attributes["num_scan_inputs"].as_int()
        state, sequences = list(node.inputs[:-n_in]), node.inputs[-n_in:]
        in_axes, in_dirs = _ints(node, "scan_input_axes", n_in), _ints(node, "scan_input_directions", n_in)
        n_out = len(body.outputs) - len(state)
        out_axes, out_dirs = _ints(node, "scan_output_axes", n_out), _ints(node, "scan_output_directions", n_out)
    true = const("cond", np.array(True)) if loop else None
    scanned = []
    for i in range(steps):
        if loop:
            feeds = [const(f"iter{i}", np.array(i, np.int64)), true, *state]
        else:
            feeds = [*state, *(emit("Gather", [x, const(f"index{i}", np.array(steps - 1 - i if d else i, np.int64))], axis=a)
                               for x, a, d in zip(sequences, in_axes, in_dirs))]
        outs = _splice(graph, body, feeds, i, nodes)[1 if loop else 0:]
        state, scanned = outs[:len(state)], [*scanned, outs[len(state):]]
    stacked = []
    for k, axis in enumerate(out_axes):
        parts = [emit("Unsqueeze", [step[k], const(f"axis{axis}", np.array([axis], np.int64))]) for step in scanned]
        stacked.append(emit("Concat", parts[::-1] if out_dirs and out_dirs[k] else parts, axis=axis))
    return [*state, *stacked]


def _splice(graph: ir.Graph, body: ir.Graph, feeds: list[ir.Value], step: int | None, nodes: list[ir.Node]) -> list[ir.Value]:
    """Append a copy of `body` reading `feeds` (outer values stay shared) to `nodes`; its outputs."""
    copy = body.clone(allow_outer_scope_values=True)
    fed = dict(zip(copy.inputs, feeds))
    outputs = [fed.get(v, v) for v in copy.outputs]
    copy.outputs.clear()
    for inp, feed in fed.items():
        ir.convenience.replace_all_uses_with(inp, feed)
    body_nodes = list(copy)
    copy.remove(body_nodes)
    suffix = "" if step is None else f"_step{step}"
    for n in body_nodes:
        n.name = f"{n.name or n.op_type}{suffix}"
        for out in n.outputs:
            out.name = unique_name(graph, f"{out.name or n.op_type}{suffix}")
    nodes.extend(body_nodes)
    return outputs
