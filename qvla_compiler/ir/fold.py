"""Fold a per-output-channel factor into a linear's constants: y' = y * f (exact, no new node).

A linear's output channel j is column j of W (K, N) plus b_j; scaling it means scaling that column
and b_j. Where the weight already sits behind a DequantizeLinear, the column's scale(s) are
scaled instead, so the integer weight is untouched and the fold stays exact after quantization.
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir

from qvla_compiler.ir import graph as g


def scale_constant(value: ir.Value, factor: np.ndarray) -> None:
    arr = value.const_value.numpy()
    value.const_value = ir.tensor((arr * factor).astype(arr.dtype), name=value.name)


def scale_output_channels(node: ir.Node, bias: ir.Value | None, factor: np.ndarray) -> None:
    """Multiply output channel j of the linear `node` (MatMul or Gemm) and its bias by factor[j]."""
    factor = np.asarray(factor, np.float32)
    value, transposed, dq = _weight_source(node)
    if dq is not None:  # scale the column's dequantize scale(s): the integer weight is untouched
        scale = dq.inputs[1]
        scale_constant(scale, factor if scale.const_value.numpy().ndim == 1 else factor[None, :])
    else:
        scale_constant(value, factor[:, None] if transposed else factor[None, :])
    if bias is not None:
        scale_constant(bias, factor)


def _weight_source(node: ir.Node) -> tuple[ir.Value, bool, ir.Node | None]:
    """(value, stored (N, K)?, DQ node): the float constant the weight operand traces back to
    (graph.trace_weight), or, once quantized, the DequantizeLinear behind Identity / Transpose."""
    transposed = bool(node.op_type == "Gemm" and node.attributes.get_int("transB", 0))
    src = g.trace_weight(node.inputs[1])
    if src is not None and src.constant.const_value is not None:
        return src.constant, transposed ^ (src.transpose is not None), None
    value = node.inputs[1]
    while (producer := value.producer()) is not None and producer.op_type in ("Identity", "Transpose"):
        transposed ^= producer.op_type == "Transpose"
        value = producer.inputs[0]
    if producer is not None and producer.op_type == "DequantizeLinear":
        return value, transposed, producer
    raise ValueError(f"the weight of {node.name} is not a constant")


def _weight_value(node: ir.Node) -> tuple[ir.Value, bool]:
    """The float constant holding the linear's weight and whether it is stored (N, K)."""
    value, transposed, dq = _weight_source(node)
    if dq is not None:
        raise ValueError(f"the weight of {node.name} is already quantized")
    return value, transposed


def scale_input_channels(node: ir.Node, factor: np.ndarray) -> None:
    """Multiply input channel (row) j of the float weight by factor[j]: W' = diag(f) W."""
    value, transposed = _weight_value(node)
    factor = np.asarray(factor, np.float32)
    scale_constant(value, factor[None, :] if transposed else factor[:, None])


def _mapped(value: ir.Value, fn) -> None:
    arr = value.const_value.numpy()
    value.const_value = ir.tensor(fn(arr.astype(np.float64)).astype(arr.dtype), name=value.name)


def rotate_output_channels(node: ir.Node, bias: ir.Value | None, rotation: np.ndarray) -> None:
    """y' = y R: W' = W R (stored (N, K): R^T W), b' = b R."""
    value, transposed = _weight_value(node)
    _mapped(value, (lambda w: rotation.T @ w) if transposed else (lambda w: w @ rotation))
    if bias is not None:
        _mapped(bias, lambda b: b @ rotation)


def rotate_input_channels(node: ir.Node, rotation: np.ndarray) -> None:
    """For an input rotated as x R, keep y: W' = R^T W (stored (N, K): W R)."""
    value, transposed = _weight_value(node)
    _mapped(value, (lambda w: w @ rotation) if transposed else (lambda w: rotation.T @ w))


def weight_matrix(node: ir.Node) -> np.ndarray:
    """The float weight as (K, N), whatever its storage."""
    value, transposed = _weight_value(node)
    w = value.const_value.numpy()
    return w.T if transposed else w
