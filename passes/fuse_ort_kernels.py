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
The output is for ONNX Runtime only: SimplifiedLayerNormalization and SkipSimplifiedLayer-
Normalization sit in the default domain without an ONNX schema (as ORT's own transformer
optimizer writes them), so `onnx.checker` rejects the file; ORT loads and runs it.
"""

from __future__ import annotations

from collections import Counter

import onnx_ir as ir


class FuseOrtKernels(ir.passes.InPlacePass):
    def __init__(self, context=None):
        """`context` (a CompileContext): the fusion counts go to its report (`calibration["fusions"]`)."""
        super().__init__()
        self.context = context
        self.fusions: dict[str, int] = {}

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        from onnxscript.rewriter.ort_fusions import optimize_for_ort

        before = Counter(n.op_type for n in model.graph)
        fused, counts = optimize_for_ort(model)
        if fused is not model:  # the pass is in place: keep the caller's model object
            raise RuntimeError("optimize_for_ort returned a new model")
        self.fusions = {k: v for k, v in counts.items() if v}
        if self.context is not None:
            self.context.calibration["fusions"] = self.fusions
        return ir.passes.PassResult(model, modified=Counter(n.op_type for n in model.graph) != before)
