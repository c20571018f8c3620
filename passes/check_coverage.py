"""Coverage: what the roles pass found, checked against what the graph's structure implies.

A linear the role finder cannot place gets role `other` and stays float, so a graph it only partly
understands still compiles. This pass (an analysis after SelectLinears: the model is unchanged) says
where that happened, one `Gap` per finding, so a partly quantized model is never passed off as a
whole one. The kinds (`RULES`), in the llm and action regions (the ones a layout quantizes) unless noted:

    attention_incomplete   an attention block whose q, k or v side is computed by something that is
                           not a linear, graph input or constant, or whose output reaches no O projection
    mlp_missing            a region with attention blocks and fewer than one `mlp` linear per two blocks
    unclassified_linear    an `other` linear wired like a block's: it reads a normalized residual stream
                           and writes back onto it, or adds onto a stream a norm reads (final heads, the
                           action in/out projections and --role-override's `other`s are expected)
    atm_skipped            (after the compile, `atm_gaps`) an action q projection given no ATM temperature
    subgraph_linears       any region: a constant-weight MatMul/Gemm inside a Loop/Scan/If body (not entered)
    weights_not_linear     a MatMul/Gemm of activations and a large constant read through Gather/Slice/
                           reshapes (mixture-of-experts weights, a rank-3 batch of weights): left float

`CheckCoverage` writes the gaps as `Coverage`; `coverage_section` is the report's `coverage` entry and
the CLI prints one `note:` line per gap (`--strict`: exit 3, nothing written). Each rule in full:
docs/design-notes.md, *Coverage rules*.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Iterator, Sequence

import onnx_ir as ir

from qvla_compiler.ir import fused_attention
from qvla_compiler.ir import graph as g
from qvla_compiler.ir import ops
from qvla_compiler.ir.results import AttentionSites, CompileInputs, CompilePass, Coverage, Results, Roles
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.passes.find_layer_roles import _as_linear, _find_attentions, _is_residual_add, _summands

# kind -> the one-line reason a note gives (a gap's `detail` adds what was seen)
RULES = {
    "attention_incomplete": "attention blocks whose q/k/v/o projections were not all found",
    "mlp_missing": "attention blocks with (almost) no MLP found beside them",
    "unclassified_linear": "linears of role `other`, left float, wired like a block's linears",
    "atm_skipped": "action-head q projections that got no ATM temperature",
    "subgraph_linears": "linears inside Loop/Scan/If bodies, left float: the roles pass does not enter them",
    "weights_not_linear": "matrix products of activations and stored weights that are not linears qvla quantizes, "
                          "left float",
}
_WEIGHT_MIN_SIZE = 256  # elements: smaller constants are scales and masks, not weights
QUANTIZED_REGIONS = ("llm", "action")  # the regions some layout quantizes (core.config)
# Ops that normalize their input: fused norms, and ReduceMean, the core of every hand-written one.
_NORMALIZERS = frozenset({"ReduceMean", "LayerNormalization", "RMSNormalization", "SimplifiedLayerNormalization"}) | ops.SKIP_NORM_OPS
_STREAM_DEPTH = 16  # back from a linear's input to its stream (as the MLP finder walks)
_BLOCK_DEPTH = 48  # forward from a linear's output to the residual Add that closes its block


@dataclasses.dataclass(frozen=True)
class Gap:
    kind: str
    linears: tuple[str, ...]
    detail: str
    sites: int = 1  # how many places (unrolled steps, layers) showed it

    @property
    def reason(self) -> str:
        return f"{RULES[self.kind]} ({self.detail})"

    def as_dict(self) -> dict:
        return {"kind": self.kind, "linears": list(self.linears), "reason": self.reason, "sites": self.sites}


def coverage_note(gap: dict, shown: int = 3) -> str:
    """One line for a report gap (`Gap.as_dict`): the CLI's `note:` text."""
    names = gap["linears"]
    listed = ", ".join(names[:shown]) + (f" and {len(names) - shown} more" if len(names) > shown else "")
    where = f" ({gap['sites']} sites)" if gap["sites"] > 1 else ""
    return f"coverage: {gap['reason']}{where}" + (f": {listed}" if listed else "")


def find_coverage_gaps(model: ir.Model, layers: Sequence[LinearLayer], noise_input: str | None = None) -> list[Gap]:
    """The structural gaps of `layers` (find_layer_roles' result on `model`), merged per kind and
    detail (unrolled steps repeat a finding); `noise_input` as for the roles."""
    graph = model.graph
    nodes = {l.node: l for l in layers}
    is_linear = nodes.__contains__
    found: list[Gap] = []
    attentions = _find_attentions(graph, is_linear)
    regions = _attention_regions(graph, attentions, nodes, noise_input)
    for attention, region in zip(attentions, regions):
        if region in QUANTIZED_REGIONS:
            found.extend(_incomplete_attention(attention, region, nodes, is_linear))
    found.extend(_missing_mlps(Counter(regions), layers))
    found.extend(_unclassified(layers, is_linear))
    found.extend(_subgraph_linears(graph))
    found.extend(_weights_not_linear(graph, is_linear, noise_input))
    return _merged(found)


def atm_gaps(results: Results) -> list[Gap]:
    """After the compile: the action-region q projections ATM was to fold a temperature into and
    did not (ATM on, sites found: passes/fold_attention_temperature.py)."""
    found = results.get(AttentionSites)
    if not results.config.atm or results.buffer is None or found is None:
        return []
    folded = {l.weight_key for l in found.sites.q.values()}
    missed = [l for l in results[Roles].layers if l.region == "action" and l.role == "q" and l.weight_key not in folded]
    by_why: dict[str, list[str]] = {}
    for l in missed:
        by_why.setdefault(found.sites.skipped.get(l.name, "no Softmax is reached from its output"), []).append(l.name)
    return [Gap("atm_skipped", tuple(dict.fromkeys(names)), why, len(names)) for why, names in by_why.items()]


def coverage_section(results: Results) -> dict:
    """The report's `coverage`: the gaps (structural and ATM), and the counts behind the summary."""
    gaps = [*results[Coverage].gaps, *atm_gaps(results)]
    other = Counter(l.region for l in results[Roles].layers if l.role == "other")
    inside = sum(len(gap.linears) for gap in gaps if gap.kind == "subgraph_linears")
    return {"ok": not gaps, "gaps": [gap.as_dict() for gap in gaps], "roles_other": sum(other.values()),
            "roles_other_by_region": dict(sorted(other.items())), "subgraph_linears": inside}


class CheckCoverage(CompilePass):
    """`find_coverage_gaps` of the compile's layers as `Coverage`; the model is unchanged."""

    reads = (CompileInputs, Roles)
    writes = (Coverage,)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        gaps = find_coverage_gaps(model, self.results[Roles].layers, self.results.inputs.noise_input)
        self.results.put(Coverage(gaps))
        return ir.passes.PassResult(model, modified=False)


def _attention_regions(graph: ir.Graph, attentions, nodes: dict[ir.Node, LinearLayer],
                       noise_input: str | None) -> list[str]:
    """Each attention's region: its q (else o, v, k) linear's, else its query side's by data
    dependence on the policy inputs (as the roles pass gives a linear's)."""
    masks = None
    regions = []
    for attention in attentions:
        member = next((nodes[n] for r in ("q", "o", "v", "k") for n in attention.members[r]), None)
        if member is not None:
            regions.append(member.region)
            continue
        if masks is None:
            masks = _input_masks(graph, noise_input)
        mask = masks.get(attention.q_side, 0)
        regions.append(_region_of(mask))
    return regions


def _incomplete_attention(attention, region: str, nodes, is_linear) -> Iterator[Gap]:
    fa = next((fused_attention.describe(n) for n in g.consumers(attention.q_side) if fused_attention.is_fused_attention(n)),
              None) if attention.q_side is not None else None
    sides = {"q": (attention.q_side,), "k": attention.k_sides, "v": attention.v_sides}
    if fa is not None and fa.projections_inside:
        sides = {}  # com.microsoft Attention projects Q/K/V inside the op
    elif fa is not None and fa.packed:
        sides = {"q": sides["q"]}  # K and V come from the packed projection
    missing = []
    for role, values in sides.items():
        if attention.members[role]:
            continue
        if not values:
            missing.append(f"no {role} side: no PV MatMul after the Softmax")
            continue
        walk = g.walk_back(values, lambda n: n.op_type in ops.PROJECTION_OPS, is_linear, max_depth=24)
        computed = sorted({v.producer().op_type for v in walk.blocked if v.producer() is not None})
        if not walk.hits and computed:
            missing.append(f"the {role} side is computed by {'/'.join(computed)}")
    if not attention.members["o"]:
        missing.append("the output reaches no O projection")
    if missing:
        found = [nodes[n].name for r in ("q", "k", "v", "o") for n in attention.members[r]]
        yield Gap("attention_incomplete", tuple(found), f"{region}: {'; '.join(missing)}")


def _missing_mlps(attention_blocks: Counter, layers: Sequence[LinearLayer]) -> Iterator[Gap]:
    mlps = Counter(l.region for l in layers if l.role == "mlp")
    for region in QUANTIZED_REGIONS:
        blocks, found = attention_blocks.get(region, 0), mlps.get(region, 0)
        if blocks and 2 * found < blocks:
            yield Gap("mlp_missing", (), f"{region}: {blocks} attention block(s), {found} mlp linear(s)")


def _unclassified(layers: Sequence[LinearLayer], is_linear) -> Iterator[Gap]:
    for layer in layers:
        if layer.role != "other" or layer.region not in QUANTIZED_REGIONS or layer.rule == "override":
            continue  # an `other` by --role-override is the user's word
        how = _reads_and_closes_stream(layer) or _writes_stream(layer, is_linear)
        if how:
            yield Gap("unclassified_linear", (layer.name,), f"{layer.region}: {how}")


def _reads_and_closes_stream(layer: LinearLayer) -> str | None:
    """Its input is normalized from a stream that is later a summand of a residual Add its output
    reaches. The stream is a value a norm reads: conditioning that unrolled steps share (a state
    token, a time embedding added in) is upstream of one step's head and a summand in the next's.
    A mixture-of-experts router (its scores go to a TopK) is `other` by design."""
    if g.walk_forward([layer.output], lambda n: n.op_type in ops.SCORE_OPS | {"Softmax"},
                      lambda n: n.op_type == "TopK", max_depth=4).hits:
        return None
    back = g.walk_back([layer.input], lambda n: n.op_type in ops.POINTWISE_OPS | ops.NORM_OPS | ops.SHAPING_OPS,
                       lambda n: False, max_depth=_STREAM_DEPTH)
    if not any(n.op_type in _NORMALIZERS for n in back.passed):
        return None
    stream = {v for v in back.reached if _normalized(v)}
    stream |= {n.outputs[3] for n in back.passed if n.op_type in ops.SKIP_NORM_OPS and len(n.outputs) > 3}
    forward = g.walk_forward([layer.output], lambda n: True, lambda n: False, max_depth=_BLOCK_DEPTH)
    adds = [n for n in forward.passed if _is_residual_add(n)]
    if any(v in stream and v not in forward.reached for add in adds for v in _summands(add)):
        return "reading a normalized residual stream their output is added back to"
    return None


def _writes_stream(layer: LinearLayer, is_linear) -> str | None:
    """Its output is added, through bias/gate/reshape ops, onto a value a norm reads."""
    walk = g.walk_forward([layer.output], lambda n: n.op_type in ops.RESIDUAL_PATH_OPS and not _is_residual_add(n),
                          _is_residual_add, max_depth=4)
    for add in walk.hits:
        others = [v for v in _summands(add) if v is not None and v not in walk.reached]
        if (add.op_type in ops.SKIP_NORM_OPS and others) or any(_normalized(v) for v in others):
            return "output added onto a residual stream"
    return None


def _normalized(value: ir.Value) -> bool:
    """A norm reads `value` (through casts, or squared first: x * x, Pow(x, 2))."""
    walk = g.walk_forward([value], lambda n: n.op_type in ops.CAST_OPS | {"Pow", "Mul"}, lambda n: n.op_type in _NORMALIZERS,
                          max_depth=2)
    return bool(walk.hits)


def _weights_not_linear(graph: ir.Graph, is_linear, noise_input: str | None) -> Iterator[Gap]:
    masks = None
    for node in graph:
        if node.op_type not in ("MatMul", "Gemm") or node.domain not in ("", "ai.onnx") or is_linear(node):
            continue
        stored = [v for v in node.inputs[:2] if _stored_weight(v)]
        if len(stored) != 1:
            continue
        if masks is None:
            masks = _input_masks(graph, noise_input)
        activation = next(v for v in node.inputs[:2] if v is not stored[0])
        mask = masks.get(activation, 0)
        region = _region_of(mask)
        if region in ("action", "llm"):
            how = "/".join(sorted({n.op_type for n in g.walk_back([stored[0]], lambda n: n.op_type in ops.WEIGHT_SELECT_OPS,
                                                                 lambda n: False, max_depth=8).passed})) or "as is"
            yield Gap("weights_not_linear", (node.name or "MatMul",), f"{region}: a weight read through {how}")


def _stored_weight(value: ir.Value | None) -> bool:
    """`value` is a large constant, or one read through selections and reshapes."""
    walk = g.walk_back([value], lambda n: n.op_type in ops.WEIGHT_SELECT_OPS, lambda n: False, max_depth=8)
    return any((t := g.constant_tensor(v)) is not None and len(t.shape) >= 2 and t.size >= _WEIGHT_MIN_SIZE
               for v in walk.reached)


def _input_masks(graph: ir.Graph, noise_input: str | None) -> dict[ir.Value, int]:
    """find_layer_roles' dependence on the policy inputs (g.input_dependence); none where the inputs
    are not found (the roles said so already)."""
    try:
        inputs = g.policy_inputs(graph, noise_input)
    except ValueError:
        inputs = g.PolicyInputs([], [], [])
    return g.input_dependence(graph, inputs)


def _region_of(mask: int) -> str:
    if mask >> g.CHAIN_SHIFT:
        return "action"
    return "llm" if mask & g.TOKENS_BIT else "vision" if mask & g.IMAGE_BIT else "io"


def _subgraph_linears(graph: ir.Graph) -> Iterator[Gap]:
    for owner, body in _bodies(graph):
        owned = f"{owner.op_type} {owner.name}" if owner.name else owner.op_type
        names = [f"{owner.name or owner.op_type}/{lin.name or n.op_type}" for n in _all_nodes(body)
                 if (lin := _as_linear(n, n.name)) is not None]
        if names:
            yield Gap("subgraph_linears", tuple(names), f"{len(names)} in the body of {owned}")


def _bodies(graph: ir.Graph) -> Iterator[tuple[ir.Node, ir.Graph]]:
    """(the top-level node that owns it, subgraph) for each subgraph attribute of the graph's nodes."""
    for node in graph:
        for attr in node.attributes.values():
            if attr.type == ir.AttributeType.GRAPH:
                yield node, attr.as_graph()
            elif attr.type == ir.AttributeType.GRAPHS:
                yield from ((node, body) for body in attr.as_graphs())


def _all_nodes(graph: ir.Graph) -> Iterator[ir.Node]:
    """The nodes of `graph` and of every subgraph nested in it."""
    for node in graph:
        yield node
    for _, body in _bodies(graph):
        yield from _all_nodes(body)


def _merged(gaps: list[Gap]) -> list[Gap]:
    """One gap per (kind, detail): the linears of every site, each name once, and the site count."""
    merged: dict[tuple[str, str], Gap] = {}
    for gap in gaps:
        key = (gap.kind, gap.detail)
        if key in merged:
            old = merged[key]
            gap = Gap(gap.kind, tuple(dict.fromkeys(old.linears + gap.linears)), gap.detail, old.sites + gap.sites)
        merged[key] = gap
    return list(merged.values())
