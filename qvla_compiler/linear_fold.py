"""Fold a per-output-channel factor into a linear's constants: y' = y * f (exact, no new node).

A linear's output channel j is column j of W (K, N) plus b_j; scaling it means scaling that column
and b_j. Where the weight already sits behind a DequantizeLinear, the column's scale(s) are
scaled instead, so the integer weight is untouched and the fold stays exact after quantization.
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir


def _scaled(value: ir.Value, factor: np.ndarray) -> None:
    arr = value.const_value.numpy()
    value.const_value = ir.tensor((arr * factor).astype(arr.dtype), name=value.name)


def scale_output_channels(node: ir.Node, bias: ir.Value | None, factor: np.ndarray) -> None:
    """Multiply output channel j of the linear `node` (MatMul or Gemm) and its bias by factor[j]."""
    factor = np.asarray(factor, np.float32)
    b_in = node.inputs[1]
    trans_b = node.op_type == "Gemm" and node.attributes.get_int("transB", 0)
    producer = b_in.producer()
    if b_in.const_value is not None:
        _scaled(b_in, factor[:, None] if trans_b else factor[None, :])
    elif producer is not None and producer.op_type == "Transpose" and producer.inputs[0].const_value is not None:
        _scaled(producer.inputs[0], factor[:, None])  # stored (N, K)
    elif producer is not None and producer.op_type == "DequantizeLinear":
        scale = producer.inputs[1]
        _scaled(scale, factor if scale.const_value.numpy().ndim == 1 else factor[None, :])
    else:
        raise ValueError(f"cannot fold a channel factor into the weight of {node.name}")
    if bias is not None:
        _scaled(bias, factor)
