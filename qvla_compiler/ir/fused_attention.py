"""Attention written as one node, read as the hand-written pattern's parts, and expanded for probes.

Four ops compute softmax(scale * Q K^T + bias) V in one node (qvla_compiler.ir.ops.FUSED_ATTENTION_OPS):

  Attention (ONNX, opset 23)  Q, K, V, attn_mask, past_key, past_value. 3-D inputs (B, S, heads*d)
                              with q_num_heads / kv_num_heads attributes, or 4-D (B, heads, S, d);
                              GQA when K/V have fewer heads (KV head h // (Hq/Hkv) serves query head
                              h); `scale` (default 1/sqrt(d)), `softcap`, `is_causal` (query i sees
                              key j <= i + past length). torch's dynamo exporter writes it at opset 23
                              for F.scaled_dot_product_attention (4-D).
  MultiHeadAttention          query, key, value, bias, key_padding_mask, attention_bias, past_key,
   (com.microsoft)            past_value, ...; 3-D query, K/V 3-D or 4-D (B, H, L, d), or packed
                              (key absent: query (B, S, H, 3, d)); `unidirectional` = causal.
  GroupQueryAttention         query, key, value, past_key, past_value, seqlens_k,
   (com.microsoft)            total_sequence_length, cos/sin caches, ..., attention_bias; 3-D;
                              packed QKV when key is absent; always causal.
  Attention (com.microsoft)   input, weights, bias, ...: the QKV projection is inside the op, so
                              there are no q/k/v linears; only its output is read (by `o`).

`describe(node)` says which values are Q, K, V (and the caches), the head counts and whether V
enters with its heads still merged ((B, L, heads*dv): split inside the op). `expand(...)` adds,
beside the node, the float-exact expansion of that one node: the logits (the softmax input: scale,
softcap, mask and causal bias applied, K repeated to the query heads), (B, Hq, S, L), and
optionally the output Y. It is used only on the throwaway clone a probe session runs
(qvla_compiler.core.probes), never on a model being compiled. `why_not_expandable` names the forms
it does not expand (they are recorded and get no logit statistics).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import onnx_ir as ir

from qvla_compiler.ir.ops import FUSED_ATTENTION_OPS

_MS = "com.microsoft"


def is_fused_attention(node: ir.Node | None) -> bool:
    return node is not None and (_domain(node), node.op_type) in FUSED_ATTENTION_OPS


def _domain(node: ir.Node) -> str:
    return "" if node.domain in ("", "ai.onnx") else node.domain


def _input(node: ir.Node, index: int) -> ir.Value | None:
    return node.inputs[index] if len(node.inputs) > index else None


def _int(node: ir.Node, name: str, default: int | None = None) -> int | None:
    attr = node.attributes.get(name)
    return attr.as_int() if attr is not None else default


def _float(node: ir.Node, name: str, default: float | None = None) -> float | None:
    attr = node.attributes.get(name)
    return attr.as_float() if attr is not None else default


def _rank(value: ir.Value | None) -> int | None:
    return None if value is None or value.shape is None else len(value.shape)


def _dim(value: ir.Value | None, axis: int) -> int | None:
    """A static dimension of `value`'s shape (None when unknown or symbolic)."""
    if value is None or value.shape is None or not -len(value.shape) <= axis < len(value.shape):
        return None
    d = value.shape[axis]
    return d if isinstance(d, int) else None


@dataclasses.dataclass(frozen=True)
class FusedAttention:
    node: ir.Node
    kind: str  # "onnx" | "mha" | "gqa" | "ms-attention"
    query: ir.Value | None  # Q; packed: Q, K and V in one; ms-attention: the op's input
    key: ir.Value | None
    value: ir.Value | None
    past_key: ir.Value | None
    past_value: ir.Value | None
    q_heads: int | None
    kv_heads: int | None
    three_d: bool  # Q enters as (B, S, heads * d)

    @property
    def op(self) -> str:
        return self.node.op_type if self.kind != "ms-attention" else "com.microsoft Attention"

    @property
    def output(self) -> ir.Value:
        return self.node.outputs[0]

    @property
    def packed(self) -> bool:
        return self.kind in ("mha", "gqa") and self.key is None

    @property
    def projections_inside(self) -> bool:
        return self.kind == "ms-attention"

    @property
    def k_sides(self) -> tuple[ir.Value, ...]:
        """The values K is computed from (a past cache is concatenated in front of the new K)."""
        sides = (self.query,) if self.packed else (self.key, self.past_key)
        return tuple(v for v in sides if v is not None)

    @property
    def v_sides(self) -> tuple[ir.Value, ...]:
        sides = (self.query,) if self.packed else (self.value, self.past_value)
        return tuple(v for v in sides if v is not None)

    @property
    def bias(self) -> ir.Value | None:
        """MultiHeadAttention's own Q/K/V bias input (added inside the op)."""
        return _input(self.node, 3) if self.kind == "mha" else None

    @property
    def present_value(self) -> ir.Value | None:
        """The op's output of V as cached (present_value), when anything reads it."""
        if self.kind == "ms-attention" or len(self.node.outputs) < 3:
            return None
        out = self.node.outputs[2]
        return out if out.name and (out.uses() or out.is_graph_output()) else None

    @property
    def value_split(self) -> bool:
        """V enters as (B, L, kv_heads * dv), its heads split inside the op (else (B, heads, L, dv))."""
        if self.kind == "onnx":
            return self.three_d
        return _rank(self.value) != 4


def describe(node: ir.Node | None) -> FusedAttention | None:
    """The parts of a fused attention node (module docstring); None for any other node."""
    if not is_fused_attention(node):
        return None
    domain, op = _domain(node), node.op_type
    if domain == "":
        q, k = _input(node, 0), _input(node, 1)
        heads = _int(node, "q_num_heads")
        if heads is not None:  # 3-D
            return FusedAttention(node, "onnx", q, k, _input(node, 2), _input(node, 4), _input(node, 5), heads,
                                  _int(node, "kv_num_heads", heads), True)
        return FusedAttention(node, "onnx", q, k, _input(node, 2), _input(node, 4), _input(node, 5), _dim(q, 1),
                              _dim(k, 1), False)
    heads = _int(node, "num_heads")
    if op == "MultiHeadAttention":
        return FusedAttention(node, "mha", _input(node, 0), _input(node, 1), _input(node, 2), _input(node, 6),
                              _input(node, 7), heads, heads, True)
    if op == "GroupQueryAttention":
        return FusedAttention(node, "gqa", _input(node, 0), _input(node, 1), _input(node, 2), _input(node, 3),
                              _input(node, 4), heads, _int(node, "kv_num_heads", heads), True)
    return FusedAttention(node, "ms-attention", _input(node, 0), None, None, None, None, heads, heads, True)


def q_head_size(fa: FusedAttention) -> int | None:
    """Q's head size d, when the static shapes (and head counts) tell it."""
    if not fa.three_d:
        return _dim(fa.query, 3)
    hidden = _dim(fa.query, -1)
    if hidden is None or not fa.q_heads:
        return None
    if fa.packed:
        if fa.kind == "gqa" and fa.kv_heads:
            total = fa.q_heads + 2 * fa.kv_heads
            return hidden // total if hidden % total == 0 else None
        return _dim(fa.query, -1) if _rank(fa.query) == 5 else None
    return hidden // fa.q_heads if hidden % fa.q_heads == 0 else None


def q_channels(fa: FusedAttention, width: int) -> int | None:
    """How many of the `width` channels of the query input are Q (its leading ones): fewer than all
    for packed QKV (GroupQueryAttention: Hq of Hq + 2 Hkv heads); None when not packed or the
    width does not split so."""
    if not fa.packed or fa.kind != "gqa" or not fa.q_heads or not fa.kv_heads:
        return None
    total = fa.q_heads + 2 * fa.kv_heads
    return width // total * fa.q_heads if width % total == 0 else None


def why_not_expandable(fa: FusedAttention) -> str | None:
    """Why the logits of this node are not expanded for probing (None: they are)."""
    n = fa.node
    if fa.projections_inside:
        return "com.microsoft Attention computes Q/K/V inside the op: no q linear"
    if (fa.q_heads is None or fa.kv_heads is None) and fa.three_d:
        return f"{fa.op}: the head counts are not known from its attributes"
    if fa.q_heads and fa.kv_heads and fa.q_heads % fa.kv_heads:
        return f"{fa.op}: {fa.q_heads} query heads are not a multiple of {fa.kv_heads} KV heads"
    if fa.kind == "onnx":
        if _input(n, 6) is not None:
            return "Attention with nonpad_kv_seqlen is not expanded"
        return None
    if fa.kind == "mha":
        if fa.packed or _rank(fa.key) == 5:
            return "MultiHeadAttention with packed QKV/KV is not expanded"
        for index, what in ((4, "key_padding_mask"), (8, "past_sequence_length"), (9, "cache_indirection")):
            if _input(n, index) is not None:
                return f"MultiHeadAttention with {what} is not expanded"
        if _rank(fa.key) == 4 and (fa.bias is not None or fa.past_key is not None):
            return "MultiHeadAttention with a 4-D key and a bias or past cache is not expanded"
        if fa.bias is not None and _dim(fa.bias, 0) is None:
            return "MultiHeadAttention's bias has no static size"
        return None
    # gqa
    if fa.past_key is not None or fa.past_value is not None:
        return "GroupQueryAttention with a KV cache (past_key/past_value) is not expanded"
    if _int(n, "do_rotary", 0):
        return "GroupQueryAttention with do_rotary is not expanded"
    if _int(n, "local_window_size", -1) != -1:
        return "GroupQueryAttention with local_window_size is not expanded"
    return None


class _Emit:
    """Nodes appended to a list, every output named under one prefix."""

    def __init__(self, prefix: str):
        self.prefix, self.nodes = prefix, []

    def __call__(self, op_type: str, inputs, **attrs) -> ir.Value:
        node = ir.node(op_type, list(inputs), attrs, name=f"{self.prefix}/{op_type}_{len(self.nodes)}")
        node.outputs[0].name = node.name
        self.nodes.append(node)
        return node.outputs[0]

    def const(self, array) -> ir.Value:
        return self("Constant", [], value=ir.tensor(np.asarray(array)))

    def ints(self, values) -> ir.Value:
        return self.const(np.asarray(values, np.int64))

    def like(self, x: float, ref: ir.Value) -> ir.Value:
        """The scalar x in ref's float type."""
        return self("CastLike", [self.const(np.float32(x)), ref])

    def scalar(self, v1: ir.Value) -> ir.Value:
        """A 1-element 1-D int tensor as a scalar."""
        return self("Squeeze", [v1, self.ints([0])])


@dataclasses.dataclass
class Expanded:
    logits: ir.Value  # (B, Hq, S, L): the softmax input
    output: ir.Value | None  # Y, with the node's layout (only when asked for)
    nodes: list[ir.Node]


def expand(graph: ir.Graph, fa: FusedAttention, logits_name: str, with_output: bool = False) -> Expanded:
    """Add the expansion of `fa` right after its node in `graph` (see module docstring); the logits
    value is named `logits_name`. The node itself is left as it is. Raises ValueError for a form
    `why_not_expandable` names."""
    why = why_not_expandable(fa)
    if why is not None:
        raise ValueError(why)
    e = _Emit(f"{logits_name}/qvla_expand")
    n = fa.node
    hq, hkv = fa.q_heads, fa.kv_heads

    def split_heads(x, heads):  # (B, S, heads * d) -> (B, heads, S, d)
        return e("Transpose", [e("Reshape", [x, e.ints([0, 0, heads, -1])])], perm=[0, 2, 1, 3])

    q, k, v = fa.query, fa.key, fa.value
    if fa.packed:  # gqa: query = [Q | K | V] along the last axis, Hq + 2 Hkv heads of d
        d = e("Div", [e("Shape", [q], start=-1), e.ints([hq + 2 * hkv])])
        sizes = e("Concat", [e("Mul", [d, e.ints([hq])]), e("Mul", [d, e.ints([hkv])]), e("Mul", [d, e.ints([hkv])])],
                  axis=0)
        node = ir.node("Split", [q, sizes], {"axis": -1}, num_outputs=3, name=f"{e.prefix}/Split_{len(e.nodes)}")
        for i, out in enumerate(node.outputs):
            out.name = f"{node.name}_{i}"
        e.nodes.append(node)
        q, k, v = node.outputs
    if fa.kind == "mha" and fa.bias is not None:
        d3 = _dim(fa.bias, 0) // 3
        q, k, v = (e("Add", [x, e("Slice", [fa.bias, e.ints([i * d3]), e.ints([(i + 1) * d3])])])
                   for i, x in enumerate((q, k, v)))
    if fa.three_d:
        q4 = split_heads(q, hq)
        k4 = split_heads(k, hkv) if _rank(k) != 4 else k
        v4 = split_heads(v, hkv) if fa.value_split else v
    else:
        q4, k4, v4 = q, k, v
    if fa.past_key is not None:
        k4 = e("Concat", [fa.past_key, k4], axis=2)
        v4 = e("Concat", [fa.past_value, v4], axis=2)
    if hq is None or hkv is None or hq != hkv:  # KV head j serves query heads j*g .. j*g + g - 1
        if hq is not None and hkv is not None:
            heads, group = e.ints([hq]), e.ints([1, 1, hq // hkv, 1, 1])
        else:  # 4-D inputs of symbolic head counts: g = Hq / Hkv at run time (1 for plain MHA)
            heads = e("Shape", [q4], start=1, end=2)
            ratio = e("Div", [heads, e("Shape", [k4], start=1, end=2)])
            group = e("Concat", [e.ints([1, 1]), ratio, e.ints([1, 1])], axis=0)

        def repeat(x):
            shape = e("Concat", [e("Shape", [x], start=0, end=1), heads, e("Shape", [x], start=2)], axis=0)
            return e("Reshape", [e("Expand", [e("Unsqueeze", [x, e.ints([2])]), group]), shape])

        k4, v4 = repeat(k4), repeat(v4)
    qk = e("MatMul", [q4, e("Transpose", [k4], perm=[0, 1, 3, 2])])
    scale = _float(n, "scale")
    if scale is None or (fa.kind != "onnx" and scale == 0.0):
        d = q_head_size(fa)
        if d is not None:
            scale_v = e.like(1.0 / math.sqrt(d), qk)
        else:
            depth = e("CastLike", [e("Shape", [q4], start=3), qk])
            scale_v = e("Reciprocal", [e("Sqrt", [e.scalar(depth)])])
    else:
        scale_v = e.like(scale, qk)
    logits = e("Mul", [qk, scale_v])
    softcap = _float(n, "softcap", 0.0)
    if softcap and softcap > 0:
        cap = e.like(softcap, qk)
        logits = e("Mul", [e("Tanh", [e("Div", [logits, cap])]), cap])
    bias = _bias(e, fa, qk, q4, k4)
    if bias is not None:
        logits = e("Add", [logits, bias])
    logits_node = e.nodes[-1]
    logits_node.outputs[0].name = logits_name
    output = None
    if with_output:
        y = e("MatMul", [e("Softmax", [logits], axis=-1), v4])
        output = e("Reshape", [e("Transpose", [y], perm=[0, 2, 1, 3]), e.ints([0, 0, -1])]) if fa.three_d else y
    graph.insert_after(n, e.nodes)
    return Expanded(logits, output, e.nodes)


def _bias(e: _Emit, fa: FusedAttention, qk: ir.Value, q4: ir.Value, k4: ir.Value) -> ir.Value | None:
    """The additive bias of the logits: mask (-inf where a boolean mask is False), attention_bias,
    causal frontier; None when there is none."""
    n = fa.node
    terms = []
    if fa.kind == "onnx" and _input(n, 3) is not None:
        mask = _input(n, 3)
        if mask.dtype == ir.DataType.BOOL:
            mask = e("Where", [mask, e.like(0.0, qk), e.like(-np.inf, qk)])
        terms.append(mask)  # as long as the keys (ONNX Runtime refuses a shorter one)
    attention_bias = {"mha": 5, "gqa": 10}.get(fa.kind)
    if attention_bias is not None and _input(n, attention_bias) is not None:
        terms.append(_input(n, attention_bias))
    causal = {"onnx": _int(n, "is_causal", 0), "mha": _int(n, "unidirectional", 0), "gqa": 1}[fa.kind]
    if causal:
        s = e("Shape", [q4], start=2, end=3)
        rows = e("Range", [e.scalar(e.ints([0])), e.scalar(s), e.scalar(e.ints([1]))])
        cols = e("Range", [e.scalar(e.ints([0])), e.scalar(e("Shape", [k4], start=2, end=3)), e.scalar(e.ints([1]))])
        if fa.past_key is not None:  # query i sees key j <= i + past length
            rows = e("Add", [rows, e.scalar(e("Shape", [fa.past_key], start=2, end=3))])
        allowed = e("LessOrEqual", [e("Unsqueeze", [cols, e.ints([0])]), e("Unsqueeze", [rows, e.ints([1])])])
        terms.append(e("Where", [allowed, e.like(0.0, qk), e.like(-np.inf, qk)]))
    if fa.kind == "gqa" and _input(n, 5) is not None:  # keys past seqlens_k[b] are padding
        limit = e("Reshape", [e("Cast", [_input(n, 5)], to=int(ir.DataType.INT64)), e.ints([-1, 1, 1, 1])])
        cols = e("Range", [e.scalar(e.ints([0])), e.scalar(e("Shape", [k4], start=2, end=3)), e.scalar(e.ints([1]))])
        valid = e("LessOrEqual", [e("Reshape", [cols, e.ints([1, 1, 1, -1])]), limit])
        terms.append(e("Where", [valid, e.like(0.0, qk), e.like(-np.inf, qk)]))
    if not terms:
        return None
    bias = terms[0]
    for t in terms[1:]:
        bias = e("Add", [bias, t])
    return bias


def expand_for_probes(graph: ir.Graph, logits: dict[str, str]) -> None:
    """In a probe session's clone: for each {logits name: fused node's output name}, expand that
    node so the logits value exists (the node keeps computing the graph's values)."""
    by_output = {node.outputs[0].name: node for node in graph if is_fused_attention(node)}
    for name, output in logits.items():
        node = by_output.get(output)
        if node is not None:
            expand(graph, describe(node), name)
