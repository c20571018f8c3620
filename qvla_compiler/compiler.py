"""The compile pipeline: QuantVLA's method as an ordered list of passes over one ONNX model.

    pass                          what it does                                  method
    LiftConstants                 one kind of constant
    InlineControlFlow             Loop/Scan/If holding linears unrolled/inlined; else exit 2
    FoldWeightViews               a packed weight read in parts: one constant per part
    Deduplicate                   one copy of a weight shared by unrolled steps
    ConvertOpset(21)              INT4 tensors, blocked DequantizeLinear and float16/bfloat16
                                  Q/DQ scales need it; checked in ORT against the original
    FindLayerRoles                structural roles and regions of every linear  roles from the graph
    SelectLinears                 the layout: (region, role) pairs quantized    LLM + DiT MLP, q/k/v/o float
    CheckCoverage                 what the roles may have missed (gaps)         report `coverage`, --strict
    RotateResidual                X W = (X Q)(Q^T W) on the backbone stream     QuaRot, verified in ORT
    SmoothActivations             X W = (X L^-1)(L W), L chosen held-out        SmoothQuant, folded
    RotateHeads                   X W_o = (X R)(R^T W_o), R into V             DuQuant-style, folded
    CalibrateActivations          s_x = percentile(|x|) / qmax; teacher stats  static scales
    SplitGemm                     Gemm -> MatMul + Add on the selected
    QuantizeLinears               W_q (MSE-clipped RTN), QDQ inserted           --target qdq ends here
    MatchAttentionTemperature     alpha per head into W_q (teacher vs student) ATM
    BalanceOutputHeads            beta per layer into W_o                       OHB
    MeasureLayerError             SQNR per quantized linear (--layer-error)
    LowerToOrtCpuPass             QDQ linears -> ORT CPU integer kernels        --target ort-cpu
    FuseOrtKernels                norms, GELU, attention -> ORT contrib kernels ort-cpu (--no-fuse: off)

Every pass shares one CompileContext (qvla_compiler.ir.context): what a pass finds (layers,
statistics, what each linear got) goes there, and the report is assembled from it. The report's
census is computed from ONNX Runtime's own optimized graph, so "on an integer kernel" is what ORT
runs, not what we meant to emit.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict

import onnx_ir as ir
import onnx_ir.passes.common  # noqa: F401  (registers ir.passes.common)

from qvla_compiler.census import INTEGER_KERNELS, census_names, kernels_in_ort
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.float_types import graph_float_types
from qvla_compiler.ir.build import opset_version
from qvla_compiler.ir.context import CompileContext
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.passes.calibrate_activations import CalibrateActivations
from qvla_compiler.passes.check_coverage import CheckCoverage, coverage_section
from qvla_compiler.passes.convert_opset import ConvertOpset
from qvla_compiler.passes.find_layer_roles import FindLayerRoles, find_layer_roles
from qvla_compiler.passes.fold_weight_views import FoldWeightViews
from qvla_compiler.passes.fold_attention_temperature import MatchAttentionTemperature
from qvla_compiler.passes.fold_output_balance import BalanceOutputHeads
from qvla_compiler.passes.fuse_ort_kernels import FuseOrtKernels
from qvla_compiler.passes.inline_control_flow import InlineControlFlow
from qvla_compiler.passes.insert_qdq import QuantizeLinears, weight_only_block
from qvla_compiler.passes.lower_ort_cpu import LowerToOrtCpuPass
from qvla_compiler.passes.measure_layer_error import MeasureLayerError
from qvla_compiler.passes.rotate_head_channels import RotateHeads
from qvla_compiler.passes.rotate_residual_stream import RotateResidual
from qvla_compiler.passes.select_linears import SelectLinears
from qvla_compiler.passes.smooth_linear_inputs import SmoothActivations
from qvla_compiler.passes.split_gemm import SplitGemm


@dataclasses.dataclass
class CompileResult:
    model: ir.Model
    report: dict

    @property
    def left_float(self) -> list[str]:
        return [l["name"] for l in self.report["layers"] if l["quantized"] and not l["on_integer_kernel"]]


def analyze(model: ir.Model, overrides=(), noise_input: str | None = None) -> list[LinearLayer]:
    """Every linear with its role and region, as a compile finds them: the model is normalized in
    place first (normalization_passes: exact rewrites, no value changes), then the roles pass."""
    for p in normalization_passes():
        p(model)
    return find_layer_roles(model, overrides, noise_input=noise_input)


def normalization_passes() -> list[ir.passes.PassBase]:
    """Exact rewrites that make every linear a MatMul/Gemm of a stored constant."""
    return [
        # Weights stored as Constant nodes become initializers, so every pass sees one kind of constant
        # (and the opset conversion, which serializes the graph, keeps external-data weights by reference).
        ir.passes.common.LiftConstantsToInitializersPass(lift_all_constants=False, size_limit=16),
        # Loop/Scan/If bodies holding linears become straight-line copies (or a one-line refusal).
        InlineControlFlow(),
        # A packed weight read in parts (Split/Slice/Gather of one constant) gives each part its own.
        FoldWeightViews(),
        # Exporters may fold a shared weight's Transpose once per unrolled step; identical copies are
        # merged so every step's linear sees the same weight (quantized once, one scale group).
        ir.passes.common.DeduplicateHashedInitializersPass(),
    ]


def analysis_passes(ctx: CompileContext) -> list[ir.passes.PassBase]:
    """Normalize the graph, find roles, select: what every later pass reads."""
    return [
        *normalization_passes(),
        # Before the roles: a conversion may rebuild the graph, and every later pass holds its nodes.
        ConvertOpset(21, ctx, when=_needs_opset_21),
        FindLayerRoles(ctx.overrides, ctx.noise_input, context=ctx, annotate=False),
        SelectLinears(ctx),
        CheckCoverage(ctx),  # analysis only: what the roles may have missed (report `coverage`)
    ]


def reparameterization_passes(ctx: CompileContext) -> list[ir.passes.PassBase]:
    """Exact-in-float rewrites before rounding; each decides from the buffer and records why."""
    return [RotateResidual(ctx), SmoothActivations(ctx), RotateHeads(ctx)]


def quantization_passes(ctx: CompileContext) -> list[ir.passes.PassBase]:
    return [
        CalibrateActivations(ctx),
        SplitGemm(ctx),
        QuantizeLinears(ctx),
        MatchAttentionTemperature(ctx),
        BalanceOutputHeads(ctx),
        MeasureLayerError(ctx),
        *([LowerToOrtCpuPass(ctx)] if ctx.config.target == "ort-cpu" else []),
        *([FuseOrtKernels(ctx)] if ctx.config.fuses else []),
        ir.passes.common.RemoveUnusedNodesPass(),
        ir.passes.common.TopologicalSortPass(),
    ]


def pipeline(ctx: CompileContext) -> list[ir.passes.PassBase]:
    return [*analysis_passes(ctx), *reparameterization_passes(ctx), *quantization_passes(ctx)]


def compile_model(model: ir.Model, buffer: CalibrationBuffer | None, config: QuantConfig, overrides=(), *,
                  noise_input: str | None = None) -> CompileResult:
    """`noise_input` names the graph input carrying the noisy action x_t (default: found from the graph).
    With `config.keep_float` or `config.error_budget` the weights kept float are chosen by measuring
    compiles of copies first (qvla_compiler.mixed_precision)."""
    config = config.resolved_for(buffer is not None)
    if config.keep_float or config.error_budget:
        from qvla_compiler.mixed_precision import compile_keeping_float

        return compile_keeping_float(model, buffer, config, overrides, noise_input)
    start = time.perf_counter()
    nodes_before = model.graph.num_nodes()
    ctx = CompileContext(config, buffer, tuple(overrides), noise_input)
    for p in pipeline(ctx):
        p(model)
    report = _report(model, ctx)
    report.update(ctx.calibration, transforms=ctx.transforms)
    report.update(nodes_before=nodes_before, nodes_after=model.graph.num_nodes(), compile_seconds=round(time.perf_counter() - start, 3))
    return CompileResult(model, report)


def _needs_opset_21(model: ir.Model, config: QuantConfig) -> bool:
    """INT4 tensors and blocked DequantizeLinear exist from opset 21 on, float16/bfloat16 scales
    of QuantizeLinear/DequantizeLinear from 19 (21 then: one version for every form). Both targets
    pass through the QDQ form, which ORT runs for the ATM/OHB student statistics before lowering."""
    low_precision = bool(graph_float_types(model) - {ir.DataType.FLOAT})
    return (config.weight_bits == 4 or config.act_bits == 4 or config.weight_block > 0 or config.kept_float_weights == "int4"
            or (low_precision and opset_version(model) < 19))


def _report(model: ir.Model, ctx: CompileContext) -> dict:
    config = ctx.config
    chosen, rest = {id(l) for l in ctx.selected}, {id(l) for l in ctx.weight_only}
    kernels = kernels_in_ort(model, census_names(model, ctx.layers, ctx.outputs))
    entries = []
    for l in ctx.layers:
        q, weight_only = id(l) in chosen, id(l) in rest
        wo_bits = config.weight_only_bits(l.region, l.role) if weight_only else None
        kernel = kernels[l.node.name]
        entries.append({
            "name": l.name, "node": l.node.name, "weight": l.weight_key, "role": l.role, "region": l.region, "step": l.step,
            "in_features": l.in_features, "out_features": l.out_features,
            "quantized": q,
            "bits": config.bits if q else f"w{wo_bits}a16" if weight_only else None,
            "weight_only": weight_only,
            "weight_block": config.weight_block if q else weight_only_block(config, wo_bits) if weight_only else None,
            "act_scale": ctx.act_scales.get(l.node.name) if q else None,
            "kernel": kernel, "on_integer_kernel": kernel in INTEGER_KERNELS,
            **({"not_lowered": ctx.not_lowered[l.node.name]} if l.node.name in ctx.not_lowered else {}),
            **(ctx.layer_error.get(l.node.name, {}) if q else {}),
        })
    sel = [e for e in entries if e["quantized"]]
    rest_entries = [e for e in entries if e["weight_only"]]
    roles = defaultdict(int)
    for e in entries:
        roles[f"{e['region']}/{e['role']}"] += 1
    return {
        # the auto options (None) as this compile resolved them
        "config": dataclasses.asdict(config) | {"weight_qmax": config.weight_qmax, "rotate_heads": config.rotate_heads},
        "layers": entries,
        "roles": dict(sorted(roles.items())),
        "coverage": coverage_section(ctx),
        "census": {
            "linears": len(entries),
            "selected": len(sel),
            "on_integer_kernel": sum(e["on_integer_kernel"] for e in sel),
            "weight_only": len(rest_entries),
            "weight_only_on_integer_kernel": sum(e["on_integer_kernel"] for e in rest_entries),
            "float_on_integer_kernel": sum(e["on_integer_kernel"] for e in entries
                                           if not e["quantized"] and not e["weight_only"]),
        },
    }
