"""Fuse the float remainder into ONNX Runtime's CPU contrib kernels (--fuse, --target ort-cpu).

After lowering, what the layout keeps float (norms, GELUs, the attention core, the residual adds)
still runs as dozens of small ops: on the bundled policy they are half of the W4A8 model's time
(issue 16's profile). onnxscript's ORT fusions (`onnxscript.rewriter.ort_fusions.optimize_for_ort`,
the rules ONNX Runtime's own transformer optimizer applies to dynamo exports) rewrite them, each
exact in float:

    RMSNorm (Pow, ReduceMean, Add eps, Sqrt, Reciprocal/Div, Mul)   -> SimplifiedLayerNormalization
    residual Add + (RMS/Layer)Norm                                  -> Skip(Simplified)LayerNormalization
    tanh-GELU / erf-GELU                                            -> FastGelu / Gelu
    scale, QK^T, mask, Softmax, PV and the head reshapes/transposes -> MultiHeadAttention / Attention

The integer kernels (MatMulIntegerToFloat, MatMulNBits, QuantizeLinear) are no pattern of these
rules, so none is undone: the compile's census, read from ORT's optimized graph afterwards, says
so for every linear. A quantized activation may still round differently where a fused kernel's
float result differs in the last bits (the fused and unfused graphs agree to ~1e-6 in float).
The output is for ONNX Runtime (its contrib ops live in com.microsoft) and passes `onnx.checker`:
the fusions write a lone RMSNorm as SimplifiedLayerNormalization in the *default* domain (where ORT
registers it, with no ONNX schema), which the checker rejects. Each of those is rewritten back into
standard ONNX (`StandardRmsNorm`): RMSNormalization from opset 23 on (the same contract: x: T,
scale: V, y: V, normalized over the last axis in stash_type), below it the primitive form,

    y = Cast(x_s * Reciprocal(Sqrt(ReduceMean(x_s * x_s, [-1]) + eps)), V) * scale,  x_s = Cast(x, stash)

An RMSNorm after a residual Add stays fused (com.microsoft.SkipSimplifiedLayerNormalization).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnx_ir as ir
from onnxscript.rewriter import pattern

from qvla_compiler.core.quiet import quiet_logger


class StandardRmsNorm(pattern.RewriteRuleClassBase):
    """Default-domain SimplifiedLayerNormalization (ORT's schema-less op) -> standard ONNX."""

    def __init__(self, opset: int):
        super().__init__(f"StandardRmsNorm{opset}")
        self.opset = opset

    def pattern(self, op, x, scale):
        return op.SimplifiedLayerNormalization(x, scale, _allow_other_attributes=True, _outputs=["y"])

    def check(self, context, x, scale, y, **_) -> pattern.MatchResult:
        result = pattern.MatchResult()
        node = y.producer()
        if node.attributes.get_int("axis", -1) != -1:
            return result.fail("normalizes over more than the last axis (the fusions write axis=-1 only)")
        if len(node.outputs) > 1 and any(v.uses() for v in node.outputs[1:]):
            return result.fail("its inverse-RMS output is used")
        if x.dtype is None or scale.dtype is None:
            return result.fail("input or scale has no known dtype")
        return result

    def rewrite(self, op, x, scale, y, **_):
        node = y.producer()
        eps = node.attributes.get_float("epsilon", 1e-5)
        stash = node.attributes.get_int("stash_type", 1)
        if self.opset >= 23:
            return op.RMSNormalization(x, scale, axis=-1, epsilon=eps, stash_type=stash)
        xs = x if x.dtype == stash else op.Cast(x, to=stash)
        square = op.Mul(xs, xs)
        mean_square = (op.ReduceMean(square, op.Constant(value_ints=[-1]), keepdims=1) if self.opset >= 18
                       else op.ReduceMean(square, axes=[-1], keepdims=1))  # axes an attribute before 18
        eps_value = op.Constant(value=ir.tensor(np.array(eps, dtype=ir.DataType(stash).numpy())))
        normalized = op.Mul(xs, op.Reciprocal(op.Sqrt(op.Add(mean_square, eps_value))))
        if scale.dtype != stash:
            normalized = op.Cast(normalized, to=scale.dtype)
        return op.Mul(normalized, scale)


def untranspose_reshaped_gemms(graph: ir.Graph) -> int:
    """Reshape -> Gemm(transA/transB) -> Reshape: the Gemm on transposed inputs instead.

    optimize_for_ort first rewrites Reshape(Gemm(Reshape(a), b, c)) into MatMul(a, b) + c without
    reading the Gemm's transA/transB (onnxscript 0.7's gemm_to_matmul_add rule), so a torchscript
    linear, Gemm(transB=1), came out multiplying by W instead of W^T: silently wrong wherever W is
    square (the variant corpus caught it). Here such a Gemm gets B^T (a constant used nowhere else
    is transposed in place, anything else through a Transpose node) and transB=0 (likewise A):
    exact, and the rule's rewrite is then right."""
    changed = 0
    for node in list(graph):
        if node.op_type != "Gemm" or node.domain not in ("", "ai.onnx") or len(node.inputs) < 2:
            continue
        fed = node.inputs[0].producer() is not None and node.inputs[0].producer().op_type == "Reshape"
        if not (fed and any(use.node.op_type == "Reshape" for use in node.outputs[0].uses())):
            continue  # not the rule's pattern: left as it is
        for index, name in ((0, "transA"), (1, "transB")):
            if node.attributes.get_int(name, 0) == 0:
                continue
            value = node.inputs[index]
            if value.const_value is not None and value.is_initializer() and len(value.uses()) == 1:
                array = np.ascontiguousarray(value.const_value.numpy().T)
                value.const_value, value.shape = ir.tensor(array, name=value.name), ir.Shape(array.shape)
            else:
                transpose = ir.node("Transpose", [value], attributes={"perm": [1, 0]})
                graph.insert_before(node, transpose)
                node.replace_input_with(index, transpose.outputs[0])
            node.attributes[name] = ir.AttrInt64(name, 0)
            changed += 1
    return changed


_NARROW = (ir.DataType.INT4, ir.DataType.UINT4)


def narrow_weight_casts(graph: ir.Graph) -> dict[str, ir.Value]:
    """{Cast output name: its INT4/UINT4 initializer}: the weights stored 4-bit and widened for ORT's
    int8 kernel at load (passes/lower_ort_cpu.py)."""
    return {n.outputs[0].name: n.inputs[0] for n in graph
            if n.op_type == "Cast" and n.inputs[0] is not None and n.inputs[0].is_initializer()
            and n.inputs[0].dtype in _NARROW}


def restore_narrow_weights(graph: ir.Graph, casts: dict[str, ir.Value]) -> int:
    """optimize_for_ort's constant folding turns a small Cast(INT4 initializer) into an INT8
    initializer (twice the bytes in the file); each such one is put back as the 4-bit initializer
    and its Cast, under the same name. Values are identical."""
    restored = 0
    for name, narrow in casts.items():
        wide = graph.initializers.get(name)
        if wide is None or wide.const_value is None or wide.dtype in _NARROW:
            continue
        if narrow.name not in graph.initializers:
            graph.register_initializer(narrow)
        cast = ir.node("Cast", [narrow], attributes={"to": wide.dtype})
        graph.insert_before(next(iter(graph)), cast)
        ir.convenience.replace_all_uses_with(wide, cast.outputs[0])
        graph.initializers.pop(name)
        cast.outputs[0].name, cast.outputs[0].shape, cast.outputs[0].type = name, wide.shape, wide.type
        restored += 1
    return restored


class FuseOrtKernels(ir.passes.InPlacePass):
    def __init__(self, context=None):
        """`context` (a CompileContext): the fusion counts go to its report (`calibration["fusions"]`)."""
        super().__init__()
        self.context = context
        self.fusions: dict[str, int] = {}

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        from onnxscript.rewriter.ort_fusions import optimize_for_ort

        before = Counter(n.op_type for n in model.graph)
        untranspose_reshaped_gemms(model.graph)
        narrow = narrow_weight_casts(model.graph)
        with quiet_logger("onnxscript"):  # the optimizer logs every node it does not fold
            fused, counts = optimize_for_ort(model)
        if fused is not model:  # the pass is in place: keep the caller's model object
            raise RuntimeError("optimize_for_ort returned a new model")
        restore_narrow_weights(model.graph, narrow)
        self.fusions = {k: v for k, v in counts.items() if v}
        opset = model.opset_imports.get("", 1)
        standardized = pattern.RewriteRuleSet([StandardRmsNorm.rule(opset)]).apply_to_model(model)
        if standardized:
            self.fusions["rms_normalization_standard"] = standardized
        if self.context is not None:
            self.context.calibration["fusions"] = self.fusions
        return ir.passes.PassResult(model, modified=Counter(n.op_type for n in model.graph) != before)
