"""Find each linear layer's role (q/k/v/o/mlp/other) and region (vision/llm/action/io) from the
ONNX graph's structure. Module names are only an override (`overrides`), never the mechanism.

Linear: a MatMul/Gemm whose B operand is a rank-2 constant, directly or through Identity/Cast and
at most one Transpose. Bias: Gemm's constant C, or the constant operand of the one Add after a MatMul.
Roles, one pattern per entry of `RULES` (recorded per linear as `rule`): `q` / `k` reach the left /
right operand of the QK^T MatMul before a Softmax, `v` the MatMul reading the Softmax, `o` reads the
attention output through the head merge; the same walks from a fused attention node's inputs and
output (qvla_compiler.ir.fused_attention). A packed projection keeps the first of q, k, v, o and lists
its sides as `parts`; a linear whose output only k (v) linears project again is `k` (`v`); `mlp` are
the linears around a pointwise activation whose output joins the residual stream they read. The rest
are `other`.
Regions, by data dependence on `graph.policy_inputs` (Shape/Size cut it): `action` = depends on the
noise input (where an Euler chain x_{i+1} = x_i +/- c*v_i reaching an output starts, else the one other
float input shaped like an output; `noise_input=` names it), or k/v read only by noise-dependent
queries over a noise-free side; `llm` = on tokens, not the noise; `vision` = on images only; `io` =
none. step (action linears): the largest i with the input depending on x_i (x_0 = noise).
Output: `Roles` on a compile (the model unchanged), or qvla.* metadata (FindLayerRolesPass). The walks
in full (the ops they cross, the fused forms, parallel residual branches): docs/design-notes.md,
*Roles: the walks*.
"""

from __future__ import annotations

import dataclasses
import fnmatch
from collections.abc import Sequence

import onnx_ir as ir

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir import fused_attention
from qvla_compiler.ir import graph as g
from qvla_compiler.ir import ops
from qvla_compiler.ir.results import CompileInputs, CompilePass, Roles
from qvla_compiler.ir.linear import REGIONS, ROLES, LinearLayer




class LayerRoleError(QvlaInputError):
    """Roles cannot be found from the graph's structure."""


# The rules, as data: what each one matched (a linear's `rule`; --explain and the report show it).
RULES = {
    "attention-q": "reaches the left operand of QK^T (the MatMul of two activations before a Softmax)",
    "attention-k": "reaches the right operand of QK^T",
    "attention-v": "reaches the right operand of the MatMul that reads the Softmax",
    "attention-o": "reads the attention output through the head merge",
    "fused-attention": "reaches an input of (q/k/v) or reads (o) one attention node: ONNX Attention, MultiHeadAttention, GQA",
    "packed": "one projection picked apart (Split/Slice/Gather) into several attention sides: the first side's role",
    "reprojected-kv": "computes a K (V) that only k (v) linears project again",
    "mlp": "reads an activation of linear outputs, and its output joins the residual stream they read",
    "mlp-parallel": "as mlp, its branch summed with another (attention) before that sum joins the stream",
    "override": "named by --role-override",
    "unmatched": "no rule matched: role other",
}


@dataclasses.dataclass
class _Attention:
    q_side: ir.Value | None
    k_sides: tuple[ir.Value, ...]  # the values the K side is computed from
    v_sides: tuple[ir.Value, ...]
    members: dict[str, list[ir.Node]]
    fused: bool = False


def _ops(names):
    return lambda node: node.op_type in names


def _as_linear(node: ir.Node, name: str | None) -> LinearLayer | None:
    if node.op_type not in ("MatMul", "Gemm") or node.domain not in ("", "ai.onnx") or len(node.inputs) < 2:
        return None
    src = g.trace_weight(node.inputs[1])
    if src is None or node.inputs[0] is None or g.is_constant(node.inputs[0]) or _int_attr(node, "transA"):
        return None
    transposed = (src.transpose is not None) != bool(_int_attr(node, "transB"))
    rows, cols = (int(d) for d in src.tensor.shape)
    in_f, out_f = (cols, rows) if transposed else (rows, cols)
    if node.op_type == "Gemm":
        bias_add, bias = None, node.inputs[2] if len(node.inputs) > 2 and g.is_constant(node.inputs[2]) else None
    else:
        bias, bias_add = g.following_bias(node.outputs[0], out_f)
    return LinearLayer(node, src.constant, src.transpose, transposed, bias, bias_add, "other", "io", None,
                       name or src.constant.name or "", in_f, out_f)


def _int_attr(node: ir.Node, name: str) -> int:
    attr = node.attributes.get(name)
    return attr.as_int() if attr is not None else 0


def _find_attentions(graph: ir.Graph, is_linear) -> list[_Attention]:
    def act_matmul(node):
        return node.op_type == "MatMul" and not is_linear(node)

    def side(value):
        return g.walk_back([value], _ops(ops.PROJECTION_OPS), is_linear, max_depth=24).hits if value is not None else []

    found = []
    for softmax in graph:
        if softmax.op_type != "Softmax":
            continue
        qk = g.walk_back([softmax.inputs[0]], _ops(ops.SCORE_OPS), act_matmul, max_depth=12).hits
        if not qk:
            continue
        fwd = g.walk_forward(softmax.outputs, _ops(ops.SCORE_OPS), act_matmul, max_depth=6)
        av = next((n for n in fwd.hits if n.inputs[0] in fwd.reached), None)
        v_side = av.inputs[1] if av is not None else None
        members = {"q": side(qk[0].inputs[0]), "k": side(qk[0].inputs[1]), "v": side(v_side), "o": []}
        if av is not None:
            merge = g.walk_forward(av.outputs, _ops(ops.HEAD_MERGE_OPS), is_linear, max_depth=8)
            members["o"] = [n for n in merge.hits if n.inputs[0] in merge.reached]
        found.append(_Attention(qk[0].inputs[0], (qk[0].inputs[1],), (v_side,) if v_side is not None else (), members))
    for node in graph:
        fa = fused_attention.describe(node)
        if fa is None:
            continue
        merge = g.walk_forward([fa.output], _ops(ops.HEAD_MERGE_OPS), is_linear, max_depth=8)
        members = {"q": [] if fa.projections_inside else side(fa.query),
                   "k": [n for v in (() if fa.packed else fa.k_sides) for n in side(v)],
                   "v": [n for v in (() if fa.packed else fa.v_sides) for n in side(v)],
                   "o": [n for n in merge.hits if n.inputs[0] in merge.reached]}
        found.append(_Attention(fa.query, fa.k_sides, fa.v_sides, members, fused=True))
    return found


def _reprojected_kv(layers: dict[ir.Node, LinearLayer], is_linear) -> dict[ir.Node, str]:
    """Linears still `other` whose output only k (only v) linears read, each reading nothing else
    (shape reads aside): {node: "k" | "v"}."""
    found = {}
    for node, layer in layers.items():
        if layer.role != "other":
            continue
        fwd = g.walk_forward([layer.output], _ops(ops.PROJECTION_OPS),
                             lambda n: is_linear(n) or n.op_type in ops.SHAPE_ONLY_OPS, max_depth=24)
        readers = [n for n in fwd.hits if is_linear(n)]
        roles = {"".join(layers[n].parts) or layers[n].role for n in readers}  # a packed kv reader is neither
        if fwd.blocked or len(roles) != 1 or not roles <= {"k", "v"}:
            continue
        if all(g.walk_back([n.inputs[0]], _ops(ops.PROJECTION_OPS), is_linear, max_depth=24).hits == [node] for n in readers):
            found[node] = roles.pop()
    return found


def _is_residual_add(node: ir.Node) -> bool:
    return (node.op_type == "Add" and not any(g.is_cast_constant(v) for v in node.inputs)) or node.op_type in ops.SKIP_NORM_OPS


def _summands(node: ir.Node) -> list[ir.Value | None]:
    """The operands of a residual Add (a Skip norm's input and skip)."""
    return list(node.inputs[:2]) if node.op_type in ops.SKIP_NORM_OPS else list(node.inputs)


def _find_mlps(layers: dict[ir.Node, LinearLayer], is_linear, taken: set[ir.Node]) -> dict[ir.Node, str]:
    """{linear: "mlp" | "mlp-parallel"} of the MLP blocks found (RULES)."""
    found: dict[ir.Node, str] = {}
    for node, layer in layers.items():
        if node in taken:
            continue
        # the hidden activation may be reshaped between the linears (linears on flattened 2-D inputs)
        hidden = g.walk_back([node.inputs[0]], _ops(ops.POINTWISE_OPS | ops.ROW_VIEW_OPS), is_linear, max_depth=24)
        ups = [n for n in hidden.hits if n not in taken]
        if hidden.blocked or not ups or len(ups) != len(hidden.hits):
            continue
        if not any(n.op_type in ops.ACTIVATION_OPS for n in hidden.passed):
            continue
        walk = g.walk_back([u.inputs[0] for u in ups], _ops(ops.POINTWISE_OPS | ops.NORM_OPS | ops.SHAPING_OPS),
                           lambda n: False, max_depth=16)
        stream = walk.reached
        # a Skip norm the walk passed normalizes a sum it also outputs: that sum is the stream too
        stream |= {n.outputs[3] for n in walk.passed if n.op_type in ops.SKIP_NORM_OPS and len(n.outputs) > 3}
        sums = _sums_to_stream(layer.output, stream)
        if sums:
            found.update(dict.fromkeys([node, *ups], "mlp" if sums == 1 else "mlp-parallel"))
    return found


def _sums_to_stream(value: ir.Value, stream: set[ir.Value], max_sums: int = 3) -> int:
    """How many residual Adds `value` passes, through bias/gate/cast/reshape ops, until one has an
    operand in `stream` (0: none within `max_sums`). An Add of branches none of which is the
    stream (parallel residual: attn + mlp, then + x) is followed to the Add where that sum joins."""
    starts = [value]
    for sums in range(1, max_sums + 1):
        walk = g.walk_forward(starts, lambda n: n.op_type in ops.RESIDUAL_PATH_OPS and not _is_residual_add(n),
                              _is_residual_add, max_depth=4)
        if any(v in stream and v not in walk.reached for add in walk.hits for v in _summands(add)):
            return sums
        starts = [add.outputs[3] if add.op_type in ops.SKIP_NORM_OPS else add.outputs[0] for add in walk.hits
                  if add.op_type not in ops.SKIP_NORM_OPS or len(add.outputs) > 3]
        if not starts:
            return 0
    return 0


def _region_step(layer: LinearLayer, masks, attentions: list[_Attention]) -> tuple[str, int | None]:
    mask = masks.get(layer.node.inputs[0], 0)
    if mask >> g.CHAIN_SHIFT:
        return "action", (mask >> g.CHAIN_SHIFT).bit_length() - 1
    if layer.role in ("k", "v"):
        mine = [a for a in attentions if layer.node in a.members["k"] + a.members["v"]]
        queries = [masks.get(a.q_side, 0) >> g.CHAIN_SHIFT for a in mine]
        sides = [s for a in mine for s in (a.k_sides if layer.node in a.members["k"] else a.v_sides)]
        if mine and all(queries) and not any(masks.get(s, 0) >> g.CHAIN_SHIFT for s in sides):
            steps = {q.bit_length() - 1 for q in queries}
            return "action", steps.pop() if len(steps) == 1 else None
    if mask & g.TOKENS_BIT:
        return "llm", None
    return ("vision" if mask & g.IMAGE_BIT else "io"), None


def _disambiguate_names(layers: list[LinearLayer]) -> None:
    """Distinct weights under one module name (torch's MultiheadAttention calls its in_proj and
    out_proj from its own scope) are told apart by what they compute (`.qkv`, `.q`, `.kv`, `.o`,
    `.mlp`), then by order of first use (`.mlp.0`, `.mlp.1`) where that is not enough."""
    for tell in (lambda l: "".join(l.parts) or l.role, lambda l: str(order[l.name].index(l.weight_key))):
        order: dict[str, list[str]] = {}
        for layer in layers:
            keys = order.setdefault(layer.name, [])
            if layer.weight_key not in keys:
                keys.append(layer.weight_key)
        for layer in layers:
            if len(order[layer.name]) > 1:
                layer.name = f"{layer.name}.{tell(layer)}"


def find_layer_roles(model: ir.Model, overrides: Sequence[tuple[str, str]] = (), *,
                     noise_input: str | None = None) -> list[LinearLayer]:
    """Every linear of `model.graph` in graph order, with role, region and step (see module doc).
    `overrides`: (fnmatch pattern on the display or node name, role), applied in order after
    structural detection."""
    for pattern, role in overrides:
        if role not in ROLES:
            raise LayerRoleError(f"role override {pattern!r}: unknown role {role!r} (expected one of {ROLES})")
    graph = model.graph
    namer = g.scope_namer(graph)
    layers = {n: layer for n in graph if (layer := _as_linear(n, namer(n) or n.name)) is not None}
    if not layers:
        raise LayerRoleError("no linear layer (MatMul/Gemm with a constant weight) in the graph")
    attentions = _find_attentions(graph, lambda n: n in layers)
    sides: dict[ir.Node, set[str]] = {}
    for role in ("o", "v", "k", "q"):  # later assignments win: q, then k, v, o
        for attention in attentions:
            for node in attention.members[role]:
                layers[node].role = role
                layers[node].rule = "fused-attention" if attention.fused else f"attention-{role}"
                sides.setdefault(node, set()).add(role)
    for node, found in sides.items():
        if len(found & {"q", "k", "v"}) > 1:
            layers[node].parts = tuple(r for r in ("q", "k", "v") if r in found)
            layers[node].rule = "packed"
    for node, role in _reprojected_kv(layers, lambda n: n in layers).items():
        layers[node].role, layers[node].rule = role, "reprojected-kv"
    for node, rule in _find_mlps(layers, lambda n: n in layers, {n for n, lay in layers.items() if lay.role != "other"}).items():
        layers[node].role, layers[node].rule = "mlp", rule
    _disambiguate_names(list(layers.values()))
    structural = any(layer.role != "other" for layer in layers.values())
    overridden = False
    for layer in layers.values():
        for pattern, role in overrides:
            if fnmatch.fnmatchcase(layer.name, pattern) or fnmatch.fnmatchcase(layer.node.name or "", pattern):
                layer.role, layer.rule, overridden = role, "override", True
    if not structural and not overridden:
        raise LayerRoleError(f"no Softmax attention or MLP block found among {len(layers)} linear layers: "
                             "cannot tell q/k/v/o/mlp apart (an attention-free mixer, e.g. a state-space or "
                             "convolution block, has no layout); use --role-override")
    try:
        inputs = g.policy_inputs(graph, noise_input)
    except ValueError as exc:
        raise LayerRoleError(str(exc)) from None
    masks = g.input_dependence(graph, inputs)
    for layer in layers.values():
        layer.region, layer.step = _region_step(layer, masks, attentions)
    return list(layers.values())


class FindLayerRolesPass(ir.passes.InPlacePass):
    """Annotate each linear node's metadata_props with qvla.role / qvla.region / qvla.step /
    qvla.name; the found layers are kept in `self.layers` after the call."""

    def __init__(self, overrides: Sequence[tuple[str, str]] = (), noise_input: str | None = None):
        super().__init__()
        self.overrides, self.noise_input = tuple(overrides), noise_input
        self.layers: list[LinearLayer] = []

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        self.layers = find_layer_roles(model, self.overrides, noise_input=self.noise_input)
        modified = False
        for layer in self.layers:
            props = layer.node.metadata_props
            wanted = {"qvla.role": layer.role, "qvla.region": layer.region, "qvla.name": layer.name}
            if layer.step is not None:
                wanted["qvla.step"] = str(layer.step)
            elif props.pop("qvla.step", None) is not None:
                modified = True
            for key, value in wanted.items():
                if props.get(key) != value:
                    props[key] = value
                    modified = True
        return ir.passes.PassResult(model, modified)


class FindLayerRoles(CompilePass):
    """On a compile: the roles as `Roles`, the nodes left as they are (the output carries no qvla
    metadata); each linear's final output tensor name is kept, which rewrites preserve and the
    census finds the linear by."""

    reads = (CompileInputs,)
    writes = (Roles,)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        inputs = self.results.inputs
        layers = find_layer_roles(model, inputs.overrides, noise_input=inputs.noise_input)
        self.results.put(Roles(list(layers), {l.node.name: l.output.name for l in layers}))
        return ir.passes.PassResult(model, modified=False)
