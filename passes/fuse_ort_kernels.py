"""Fuse the float remainder into ONNX Runtime's CPU contrib kernels (--fuse, --target ort-cpu).

What the layout keeps float after lowering (norms, GELUs, the attention core, the residual adds) is
rewritten by onnxscript's ORT fusions (`onnxscript.rewriter.ort_fusions.optimize_for_ort`, the rules
ONNX Runtime's own transformer optimizer applies to dynamo exports), each exact in float:

    RMSNorm (Pow, ReduceMean, Add eps, Sqrt, Reciprocal/Div, Mul)   -> SimplifiedLayerNormalization
    residual Add + (RMS/Layer)Norm                                  -> Skip(Simplified)LayerNormalization
    tanh-GELU / erf-GELU                                            -> FastGelu / Gelu
    scale, QK^T, mask, Softmax, PV and the head reshapes/transposes -> MultiHeadAttention / Attention

Which run: `kinds` (--fusions; qvla_compiler/ir/ort_fusion_kinds.py). The default leaves out
`sdpa-as-mha` (an SDPA no attention pattern took, wrapped into MultiHeadAttention by Transposes),
measured slower than the attention it replaces; where such a site is left, the graph is fused again
without the attention kind (report `attention_left_out`): the intermediate SDPA has no kernel.

The integer kernels (MatMulIntegerToFloat, MatMulNBits, QuantizeLinear) are no pattern of these rules,
so none is undone (the census says so per linear); a quantized activation may still round differently
where a fused kernel's float result differs in the last bits. A lone RMSNorm is written back as ONNX
RMSNormalization (opset 23 on) or its primitive form (`StandardRmsNorm`), so the output passes
`onnx.checker`. The fused graph is checked against the unfused one in ORT on a buffer sample and
dropped where they disagree. Output: the report's `fusions` (counts; `dropped` and why; `held_out`,
the nodes of an elementwise remainder left out: qvla_compiler.ir.fusible_region). The upstream faults
repaired around the fusions (qvla_compiler.ir.ort_fusion_repairs) and their compile time
(qvla_compiler.ir.ort_fusion_speed): docs/design-notes.md, *onnxscript's ORT fusions*.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection

import numpy as np
import onnx_ir as ir
from onnxscript.rewriter import pattern
from onnxscript.rewriter.ort_fusions import optimize_for_ort

from qvla_compiler.core.probes import make_session
from qvla_compiler.core.quiet import quiet_logger
from qvla_compiler.core.config import AUTO_FUSIONS
from qvla_compiler.ir.ort_fusion_kinds import only_fusion_kinds
from qvla_compiler.ir.ort_fusion_repairs import (cos_sin_cache_per_site, narrow_weight_casts, restore_narrow_weights,
                                                 untranspose_reshaped_gemms)
from qvla_compiler.ir.fusible_region import fusible_region
from qvla_compiler.ir.ort_fusion_speed import linear_pattern_matching
from qvla_compiler.ir.results import CompileInputs, CompilePass, FusionRecord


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


class FuseOrtKernelsPass(ir.passes.InPlacePass):
    """The fusions, then a check on `sample` (a feed; None: no check) that ORT runs the fused graph
    to the unfused one's outputs (`fused_disagreement`); where it does not, the unfused graph is
    kept and `fusions` says why (`{"dropped": reason}`): a fault of the rewriter costs speed, never
    a wrong or unloadable output."""

    def __init__(self, sample: dict[str, np.ndarray] | None = None, kinds: Collection[str] = AUTO_FUSIONS):
        super().__init__()
        self.sample = sample
        self.kinds = tuple(kinds)
        self.fusions: dict[str, int | str] = {}

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        before = Counter(n.op_type for n in model.graph)
        original = model.clone()  # shares the tensors
        self.fusions = _fuse(model, self.kinds)
        if "sdpa-as-mha" not in self.kinds and any(n.domain == SDPA_DOMAIN for n in model.graph):
            # an attention site only the SDPA pattern took has no kernel without sdpa-as-mha: the graph
            # is fused again without the attention kind, its attention the ops ORT runs unfused
            model.graph = original.clone().graph
            kinds = tuple(k for k in self.kinds if k != "attention")
            self.fusions = {**_fuse(model, kinds), "attention_left_out": "a site matched only as SDPA (sdpa-as-mha off)"}
        problem = fused_disagreement(original, model, self.sample) if self.sample is not None else None
        if problem:
            model.graph = original.graph
            self.fusions = {"dropped": problem}
        return ir.passes.PassResult(model, modified=Counter(n.op_type for n in model.graph) != before)


SDPA_DOMAIN = "ai.onnxruntime._fusion"  # onnxscript's intermediate SDPA op: no runtime kernel


def _fuse(model: ir.Model, kinds: Collection[str]) -> dict[str, int | str]:
    """optimize_for_ort's fusions of `kinds` on `model`, in place, with qvla's repairs around them;
    the counts (and `held_out`, `rms_normalization_standard`) of what was fused."""
    untranspose_reshaped_gemms(model.graph)
    narrow = narrow_weight_casts(model.graph)
    # the optimizer logs every node it does not fold; the rewriting made linear (ort_fusion_speed);
    # the elementwise remainder no fusion can reach held out (fusible_region)
    with quiet_logger("onnxscript"), cos_sin_cache_per_site(), linear_pattern_matching(), only_fusion_kinds(kinds):
        with fusible_region(model) as held:
            fused, counts = optimize_for_ort(model)
        if fused is not model:  # the pass is in place: keep the caller's model object
            raise RuntimeError("optimize_for_ort returned a new model")
        restore_narrow_weights(model.graph, narrow)
        fusions: dict[str, int | str] = {k: v for k, v in counts.items() if v}
        standardized = pattern.RewriteRuleSet([StandardRmsNorm.rule(model.opset_imports.get("", 1))]).apply_to_model(model)
    if standardized:
        fusions["rms_normalization_standard"] = standardized
    if held.note():
        fusions["held_out"] = held.note()
    return fusions


class FuseOrtKernels(CompilePass):
    """On a compile: the fusions checked on the buffer's first sample (no buffer: no check); the
    counts, or why the fusions were dropped, go to the report's `fusions`."""

    reads = (CompileInputs,)
    writes = (FusionRecord,)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        buffer, config = self.results.buffer, self.results.config
        fusing = FuseOrtKernelsPass(next(buffer.batches(1)) if buffer is not None else None, config.fusion_kinds)
        result = fusing(model)
        self.results.put(FusionRecord({"fusions": fusing.fusions}))
        return result


FUSED_TOLERANCE = 2e-2  # relative: a W4A8 activation next to a rounding boundary may flip one step


def fused_disagreement(unfused: ir.Model, fused: ir.Model, feed: dict[str, np.ndarray]) -> str | None:
    """Why the fused graph is not the unfused one in ORT on `feed` (it fails to load or run, or an
    output's sum |fused - unfused| / sum |unfused| exceeds FUSED_TOLERANCE), else None."""
    want = make_session(unfused).run(None, feed)
    try:
        got = make_session(fused).run(None, feed)
    except Exception as exc:  # ORT raises its own exception types
        return f"ONNX Runtime cannot run the fused graph ({str(exc).strip().splitlines()[0][:200]})"
    for value, a, b in zip(fused.graph.outputs, got, want):
        a, b = np.asarray(a), np.asarray(b)
        if not np.issubdtype(b.dtype, np.floating):
            continue
        a, b = a.astype(np.float64), b.astype(np.float64)
        rel = float(np.abs(a - b).sum() / max(np.abs(b).sum(), 1e-30)) if np.isfinite(a).all() else float("inf")
        if rel > FUSED_TOLERANCE:
            return f"output {value.name} differs from the unfused graph's by {rel:.3g} (relative)"
    return None
