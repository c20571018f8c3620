"""Where a linear's input X comes from, and whether a transform of X can be folded there.

An activation-side transform X -> X T (T diagonal for smoothing, orthogonal for rotation) must not
become a run-time op; it is folded into whatever produces X:

  norm     X = N(x) * gamma (a Mul by a constant vector, or the scale and bias of LayerNormalization,
           RMSNormalization, SimplifiedLayerNormalization, Skip(Simplified)LayerNormalization's
           normalized output): diagonal T folds into gamma (and beta). Rotations do not (gamma is
           elementwise).
  linear   X is (a reshaping of) another linear's output: any T folds into that linear's output
           channels. Also through attention: X = merge_heads(softmax(.) @ V) with V from the `v`
           linear, where T must act within each head (block diagonal) or be diagonal. The same
           through a fused attention node (ONNX Attention, com.microsoft MultiHeadAttention /
           GroupQueryAttention) whose V input is the `v` linear's output: V's heads are split
           inside the op when it is 3-D ((B, L, heads*dv)), so the head size comes from the op's
           head count (`head_size`), else from V's last axis as for the hand-written pattern.
           Not when the op appends V to a past cache, outputs the cached V, adds its own bias
           to V (MultiHeadAttention's `bias`), or V is packed with Q/K or computed inside the op.
  gate     X = act(g) * U with U a linear's output (SwiGLU / GeGLU): diagonal T folds into U's
           output channels; a rotation does not survive the elementwise product.
  none     anything else (an adaptive norm whose scale is computed, a GELU output): no fold.
"""

from __future__ import annotations

import dataclasses

import onnx_ir as ir

from qvla_compiler.ir import fused_attention, ops
from qvla_compiler.ir.linear import LinearLayer


@dataclasses.dataclass
class Producer:
    kind: str  # "norm" | "linear" | "gate" | "none"
    reason: str  # for "none": why nothing folds; else what it folds into
    gamma: ir.Value | None = None  # norm: the constant scale vector
    beta: ir.Value | None = None  # norm: LayerNormalization's bias
    linear: LinearLayer | None = None  # linear/gate: whose output channels absorb T
    through_attention: bool = False
    heads_value: ir.Value | None = None  # through attention: V split into heads, (B, H, T, head_dim)
    head_size: int | None = None  # through a fused attention whose V is 3-D: V's head size
    fused: str | None = None  # the fused attention op X comes out of (whether it folds or not)


def data_uses(value: ir.Value) -> list:
    """Uses that read the values (a Shape or Size node only reads the shape)."""
    return [u for u in value.uses() if u.node.op_type not in ("Shape", "Size")]


def _through_shape_ops(value: ir.Value) -> ir.Value | None:
    """Walk back through reshaping ops; None if a value on the way also feeds something else
    (a fold upstream would then change that other consumer too, e.g. pi0's prefix V read by the
    action expert)."""
    node = value.producer()
    while node is not None and node.op_type in ops.LAYOUT_OPS:
        value = node.inputs[0]
        if len(data_uses(value)) != 1:
            return None
        node = value.producer()
    return value


def _is_vector_constant(value: ir.Value | None, channels: int) -> bool:
    if value is None or value.const_value is None:
        return False
    shape = value.const_value.shape
    return len(shape) >= 1 and shape[-1] == channels and all(d == 1 for d in shape[:-1])


def find_producer(x: ir.Value, channels: int, by_output: dict[str, LinearLayer]) -> Producer:
    """Classify how X (with `channels` features on its last axis) is produced; see module docstring."""
    node = x.producer()
    if node is None:
        return Producer("none", "input is a graph input")
    if node.op_type == "Mul":
        consts = [i for i in node.inputs if _is_vector_constant(i, channels)]
        if len(consts) == 1:
            return Producer("norm", f"folded into norm weight {consts[0].name}", gamma=consts[0])
        for i, operand in enumerate(node.inputs):
            up = by_output.get(operand.name) if operand is not None else None
            other = node.inputs[1 - i]
            if up is not None and (other is None or by_output.get(other.name) is None):
                return Producer("gate", f"folded through the gate into {up.name}", linear=up)
        return Producer("none", "produced by an element-wise product with no linear operand")
    if node.op_type == "LayerNormalization" and _is_vector_constant(node.inputs[1], channels):
        bias = node.inputs[2] if len(node.inputs) > 2 else None
        return Producer("norm", f"folded into LayerNormalization scale {node.inputs[1].name}", gamma=node.inputs[1], beta=bias)
    if node.op_type in ops.AFFINE_NORM_INPUTS and node.op_type != "LayerNormalization" and x is node.outputs[0]:
        at_scale, at_bias = ops.AFFINE_NORM_INPUTS[node.op_type]
        scale = node.inputs[at_scale] if len(node.inputs) > at_scale else None
        bias = node.inputs[at_bias] if at_bias is not None and len(node.inputs) > at_bias else None
        if _is_vector_constant(scale, channels) and (bias is None or _is_vector_constant(bias, channels)):
            return Producer("norm", f"folded into {node.op_type} scale {scale.name}", gamma=scale, beta=bias)
    source = _through_shape_ops(x)
    if source is None:
        return Producer("none", "the input's producer chain also feeds other consumers")
    if source.name in by_output:
        return Producer("linear", f"folded into {by_output[source.name].name}", linear=by_output[source.name])
    fused = fused_attention.describe(source.producer())
    if fused is not None and source is fused.output:
        return _through_fused_attention(fused, channels, by_output)
    mm = source.producer()
    if mm is not None and mm.op_type == "MatMul" and mm.inputs[0].producer() is not None \
            and mm.inputs[0].producer().op_type == "Softmax":
        heads = _through_shape_ops(mm.inputs[1]) if len(data_uses(mm.inputs[1])) == 1 else None
        v = by_output.get(heads.name) if heads is not None else None
        if v is not None and len(data_uses((v.bias_add or v.node).outputs[0])) != 1:
            return Producer("none", f"the output of {v.name} also feeds another attention")
        if heads is None:
            return Producer("none", "V also feeds another attention (e.g. a prefix cache read by the action expert)")
        if v is not None and v.out_features == channels:
            return Producer("linear", f"folded through attention into {v.name}", linear=v, through_attention=True,
                            heads_value=mm.inputs[1])
        if v is not None:
            return Producer("none", "grouped-query attention: V has fewer channels than the O input")
    return Producer("none", f"produced by {node.op_type}: no constant to fold into")


def _through_fused_attention(fa: fused_attention.FusedAttention, channels: int,
                             by_output: dict[str, LinearLayer]) -> Producer:
    """X = (a reshaping of) a fused attention node's output: fold into the `v` linear, or why not."""
    def none(reason: str) -> Producer:
        return Producer("none", reason, fused=fa.op)

    if fa.projections_inside:
        return none(f"{fa.op} computes V inside the op: no v linear to fold into")
    if fa.value is None:
        return none(f"{fa.op} reads packed QKV: V is a slice of one fused projection")
    if fa.bias is not None:
        return none(f"{fa.op} adds its own bias to V")
    if fa.past_value is not None:
        return none(f"{fa.op} appends V to a past_value cache that a fold would not change")
    if fa.present_value is not None:
        return none(f"{fa.op}'s present_value output (V as cached) is read")
    heads = _through_shape_ops(fa.value) if len(data_uses(fa.value)) == 1 else None
    if heads is None:
        return none("V also feeds another attention (e.g. a prefix cache read by the action expert)")
    v = by_output.get(heads.name)
    if v is None:
        return none(f"V of {fa.op} is not a linear's output")
    if len(data_uses(v.output)) != 1:
        return none(f"the output of {v.name} also feeds another attention")
    if v.out_features != channels:
        return none("grouped-query attention: V has fewer channels than the O input")
    head_size = None
    if fa.value_split:
        if _passes_transpose(fa.value, heads):
            return none(f"V reaches {fa.op} through a Transpose: its channels are not the op's head-major V")
        if not fa.kv_heads or v.out_features % fa.kv_heads:
            return none(f"{fa.op}: V's {v.out_features} channels do not split into its KV head count")
        head_size = v.out_features // fa.kv_heads
    return Producer("linear", f"folded through {fa.op} into {v.name}", linear=v, through_attention=True,
                    heads_value=fa.value, head_size=head_size, fused=fa.op)


def _passes_transpose(value: ir.Value, source: ir.Value) -> bool:
    while value is not source:
        node = value.producer()
        if node.op_type == "Transpose":
            return True
        value = node.inputs[0]
    return False
