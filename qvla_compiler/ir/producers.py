"""Where a linear's input X comes from, and whether a transform of X can be folded there.

An activation-side transform X -> X T (T diagonal for smoothing, orthogonal for rotation) must not
become a run-time op; it is folded into whatever produces X:

  norm     X = N(x) * gamma (a Mul by a constant vector, or LayerNormalization's scale and bias):
           diagonal T folds into gamma (and beta). Rotations do not (gamma is elementwise).
  linear   X is (a reshaping of) another linear's output: any T folds into that linear's output
           channels. Also through attention: X = merge_heads(softmax(.) @ V) with V from the `v`
           linear, where T must act within each head (block diagonal) or be diagonal.
  gate     X = act(g) * U with U a linear's output (SwiGLU / GeGLU): diagonal T folds into U's
           output channels; a rotation does not survive the elementwise product.
  none     anything else (an adaptive norm whose scale is computed, a GELU output): no fold.
"""

from __future__ import annotations

import dataclasses

import onnx_ir as ir

from qvla_compiler.ir import ops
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
    source = _through_shape_ops(x)
    if source is None:
        return Producer("none", "the input's producer chain also feeds other consumers")
    if source.name in by_output:
        return Producer("linear", f"folded into {by_output[source.name].name}", linear=by_output[source.name])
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
