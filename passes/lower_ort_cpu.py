"""Lower canonical QDQ linears to the kernels ONNX Runtime's CPU provider runs in integer.

Measured on this machine (bench/kernels.py): ORT's own QDQ fusion of DQ -> MatMul -> Add is lost
to MatMulAddFusion (the linear runs as float Gemm after dequantizing), static W4A8 QDQ is never
fused, and MatMulIntegerToFloat is fast only with *unsigned* int8 activations (U8S8; signed S8S8
runs 4-10x slower than fp32). So each QDQ linear becomes one explicit contrib op:

  A8/A4, per-channel weight:  x_q = QuantizeLinear(x, s_x, 128 as uint8)        (= int8 q + 128)
                              [x_q = Clip(x_q, 120, 135)                        A4 only]
                              y = MatMulIntegerToFloat(x_q, W_q, s_x, s_w, 128, -, b)
                              int4 weights are stored as INT4 and widened by a Cast that ORT
                              constant-folds at load: 4-bit on disk, int8 kernel at run time.
  A8, blocked weight:         y = MatMulNBits(x, W_packed, s_w, bias=b, accuracy_level=4)
                              (activations re-quantized to int8 per block at run time)
  weight-only (A16):          y = MatMulNBits(x, W_packed, s_w, bias=b, accuracy_level=0)
                              a per-channel scale is repeated over K blocks, which is exact.

Every rule is written as match / check (returns the reason it does not apply) / rewrite; a linear
no rule applies to stays QDQ and the census reports it as not on an integer kernel.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import onnx_ir as ir

from qvla_compiler.ir.context import CompileContext
from qvla_compiler.ir.build import add_initializer, remove_dead, trim_optional

MS = "com.microsoft"
_ZP_U8 = 128


@dataclasses.dataclass
class QdqLinear:
    matmul: ir.Node
    x: ir.Value  # float input before the activation Q/DQ (the MatMul's A when weight-only)
    act_scale: ir.Value | None
    act_bits: int | None
    weight_q: ir.Value  # INT8 / INT4 initializer (K, N)
    weight_scale: ir.Value
    block: int  # 0 = per output channel
    bias: ir.Value | None
    bias_add: ir.Node | None

    @property
    def output(self) -> ir.Value:
        return (self.bias_add or self.matmul).outputs[0]


def match_qdq_linear(node: ir.Node) -> QdqLinear | None:
    if node.op_type != "MatMul" or node.domain != "":
        return None
    a, b = node.inputs
    wdq = b.producer() if b is not None else None
    if wdq is None or wdq.op_type != "DequantizeLinear" or wdq.inputs[0].const_value is None:
        return None
    block = wdq.attributes.get_int("block_size", 0)
    x, act_scale, act_bits = a, None, None
    adq = a.producer()
    if adq is not None and adq.op_type == "DequantizeLinear":
        q = adq.inputs[0].producer()
        if q is None or q.op_type != "QuantizeLinear":
            return None
        x, act_scale = q.inputs[0], adq.inputs[1]
        zp = adq.inputs[2] if len(adq.inputs) > 2 else None
        act_bits = 4 if zp is not None and zp.dtype == ir.DataType.INT4 else 8
    bias, bias_add = None, None
    users = node.outputs[0].uses()
    if len(users) == 1 and users[0].node.op_type == "Add" and not node.outputs[0].is_graph_output():
        add = users[0].node
        other = add.inputs[1 - users[0].idx]
        if other is not None and other.const_value is not None and len(other.shape or ()) == 1:
            bias, bias_add = other, add
    return QdqLinear(node, x, act_scale, act_bits, wdq.inputs[0], wdq.inputs[1], block, bias, bias_add)


class LowerToOrtCpuPass(ir.passes.InPlacePass):
    """Rewrite every QDQ linear into MatMulIntegerToFloat or MatMulNBits (see module docstring)."""

    def __init__(self, context: CompileContext | None = None):
        super().__init__()
        # linear node name -> reason no rule applied (the compile's context.not_lowered, when given)
        self.skipped: dict[str, str] = {} if context is None else context.not_lowered

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        graph = model.graph
        matches = [m for m in map(match_qdq_linear, list(graph)) if m is not None]
        shared: dict = {}
        for m in matches:
            reason = check(m)
            if reason:
                self.skipped[m.matmul.name] = reason
                continue
            name, out_name = m.matmul.name, m.output.name
            if m.act_bits is not None and m.block == 0:
                new_out = _rewrite_integer_to_float(graph, m, shared)
            else:
                new_out = _rewrite_nbits(graph, m)
            old = m.output
            new_out.type, new_out.shape = old.type, old.shape
            old.replace_all_uses_with(new_out, replace_graph_outputs=True)
            dead = [m.matmul.inputs[0], m.matmul.inputs[1]]
            for n in (m.bias_add, m.matmul):
                if n is not None:
                    graph.remove(n, safe=True)
            old.name, new_out.name = None, out_name
            new_out.producer().name = name
            for v in dead:
                remove_dead(graph, v)
        if any(n.domain == MS for n in graph):
            model.opset_imports.setdefault(MS, 1)
        return ir.passes.PassResult(model, modified=bool(matches))


def check(m: QdqLinear) -> str | None:
    k, n = m.weight_q.shape
    if m.act_bits == 4 and m.block:
        return "A4 with blocked weights has no ORT CPU integer kernel"
    if m.act_bits is not None and m.block == 0 and m.act_scale.const_value is None:
        return "activation scale is not a constant"
    if (m.act_bits is None or m.block) and k < 16:
        return f"K={k} is below MatMulNBits' smallest block (16)"
    return None


def _rewrite_integer_to_float(graph: ir.Graph, m: QdqLinear, shared: dict) -> ir.Value:
    """`shared` caches what several linears can read once: the uint8 zero point, one quantized
    activation per (input, scale) (q/k/v reading one norm output), one int8 widening per INT4
    weight (steps sharing a weight: one constant-folded copy in ORT, not one per step)."""
    base = m.matmul.name
    nodes = []
    if "zp" not in shared:
        shared["zp"] = add_initializer(graph, "qvla_act_zp_u8", np.array(_ZP_U8, np.uint8))
    zp = shared["zp"]
    akey = ("x", m.x.name, m.act_scale.name, m.act_bits)
    if akey not in shared:
        q = ir.node("QuantizeLinear", [m.x, m.act_scale, zp], name=f"{base}_quant")
        nodes.append(q)
        xq = q.outputs[0]
        if m.act_bits == 4:  # int8 QuantizeLinear saturates at +-127; A4 must saturate at [-8, 7]
            lo = add_initializer(graph, f"{base}_a4_lo", np.array(_ZP_U8 - 8, np.uint8))
            hi = add_initializer(graph, f"{base}_a4_hi", np.array(_ZP_U8 + 7, np.uint8))
            nodes.append(ir.node("Clip", [xq, lo, hi], name=f"{base}_a4_clip"))
            xq = nodes[-1].outputs[0]
        shared[akey] = xq
    w = m.weight_q
    if w.dtype == ir.DataType.INT4:
        wkey = ("w", w.name)
        if wkey not in shared:
            cast = ir.node("Cast", [w], {"to": ir.DataType.INT8}, name=f"{base}_w_int8")
            nodes.insert(0, cast)
            shared[wkey] = cast.outputs[0]
        w = shared[wkey]
    mm = ir.node("MatMulIntegerToFloat", trim_optional([shared[akey], w, m.act_scale, m.weight_scale, zp, None, m.bias]), domain=MS)
    graph.insert_before(m.matmul, [*nodes, mm])
    return mm.outputs[0]


def _rewrite_nbits(graph: ir.Graph, m: QdqLinear) -> ir.Value:
    q = m.weight_q.const_value.numpy().astype(np.int16)  # (K, N)
    k, n = q.shape
    bits = 4 if m.weight_q.dtype == ir.DataType.INT4 else 8
    scale = m.weight_scale.const_value.numpy().astype(np.float32)
    block = m.block or _nbits_block(k)
    blocks = -(-k // block)
    if m.block == 0:
        scale = np.repeat(scale[None, :], blocks, axis=0)  # per-channel == same scale in every block
    codes = np.full((blocks * block, n), 2 ** (bits - 1), np.int16)  # padding code = zero point = 0.0
    codes[:k] = q + 2 ** (bits - 1)
    codes = codes.T.reshape(n, blocks, block).astype(np.uint8)
    if bits == 4:
        codes = codes[..., 0::2] | (codes[..., 1::2] << 4)
    base = m.matmul.name
    packed = add_initializer(graph, f"{base}_nbits", np.ascontiguousarray(codes))
    scales = add_initializer(graph, f"{base}_nbits_scale", np.ascontiguousarray(scale.T))
    attrs = {"K": k, "N": n, "bits": bits, "block_size": block, "accuracy_level": 4 if m.act_bits else 0}
    mm = ir.node("MatMulNBits", trim_optional([m.x, packed, scales, None, None, m.bias]), attrs, domain=MS)
    graph.insert_before(m.matmul, mm)
    return mm.outputs[0]


def _nbits_block(k: int) -> int:
    """Largest power-of-two block in [16, 128] not longer than K (fewest scales, no waste)."""
    block = 16
    while block * 2 <= min(k, 128):
        block *= 2
    return block
