"""The compile pipeline: QuantVLA's method as an ordered list of passes over one ONNX model.

    pass                      reads -> writes                       what it does (method)
    FixInputs                 inputs -> inputs                      --fix-input folded, checked on the buffer
    LiftConstants, InlineControlFlow, FoldWeightViews, Deduplicate  exact normalization: every linear a
                                                                    MatMul/Gemm of a stored constant
    ConvertOpset(21)          inputs -> OpsetConversion             INT4 / blocked / float16 Q/DQ need it
    FindLayerRoles            inputs -> Roles                       roles and regions from the graph
    CheckCoverage             Roles -> Coverage                     what the roles may have missed
    SelectLinears             Roles -> Selection                    the layout (LLM + DiT MLP; q/k/v/o float)
    RotateResidualStream      Selection                             X W = (X Q)(Q^T W), QuaRot, verified  *
    SmoothLinearInputs        Selection                             X W = (X L^-1)(L W), SmoothQuant        *
    RotateHeadChannels        Selection                             X W_o = (X R)(R^T W_o), R into V        *
    FindAttentionSites        Roles -> AttentionSites               the sites ATM/OHB compare
    CalibrateFloatModel       observers -> ActivationScales, GptqHessians, TeacherStats, FloatReference,  *
                                           LinearRows (rows per call, for --cpu's kernel table)
    SplitGemm                 Selection -> Roles                    Gemm -> MatMul + Add on the quantized
    RoundWeights              Selection -> QuantizedWeights         RTN (MSE clip) or GPTQ               (*)
    InsertQdq                 QuantizedWeights -> DtypeRecord       QDQ; --target qdq ends here
    FoldAttentionTemperature  TeacherStats -> StudentStats          ATM: alpha per head into W_q          *
    FoldOutputBalance         TeacherStats -> OutputGains           OHB: beta per layer into W_o          *
    MeasureLayerError         FloatReference -> LayerErrors         --layer-error                          *
    LowerOrtCpu               Roles -> LoweringRecord               QDQ -> ORT CPU kernels (--cpu's table)
    FuseOrtKernels            -> FusionRecord                       norms, GELU, attention (--no-fuse: off)

(* runs the model over the calibration buffer; (*) GPTQ's later Hessian groups.) A pass is in the
list only when its option is on (`--no-atm` has no ATM pass). `Pipeline` checks at construction
that every result a pass reads is written by an earlier one (qvla_compiler.ir.results) and runs
the passes through one onnx-ir pass manager.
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
from qvla_compiler.ir.results import (ActivationScales, CompileInputs, LayerErrors, LoweringRecord, Results, Roles,
                                      Selection, check_order)
from qvla_compiler.passes.calibrate_float_model import CalibrateFloatModel
from qvla_compiler.passes.check_coverage import CheckCoverage, coverage_section
from qvla_compiler.passes.convert_opset import ConvertOpset
from qvla_compiler.passes.find_attention_sites import FindAttentionSites, TeacherObserver
from qvla_compiler.passes.find_layer_roles import FindLayerRoles
from qvla_compiler.passes.fix_inputs import FixInputs
from qvla_compiler.passes.fold_attention_temperature import FoldAttentionTemperature
from qvla_compiler.passes.fold_output_balance import FoldOutputBalance
from qvla_compiler.passes.fold_weight_views import FoldWeightViews
from qvla_compiler.passes.fuse_ort_kernels import FuseOrtKernels
from qvla_compiler.passes.inline_control_flow import InlineControlFlow
from qvla_compiler.passes.insert_qdq import ActivationRanges, InsertQdq
from qvla_compiler.passes.lower_ort_cpu import LinearRowsObserver, LowerOrtCpu, reads_rows
from qvla_compiler.passes.measure_layer_error import FloatReferenceObserver, MeasureLayerError
from qvla_compiler.passes.rotate_head_channels import RotateHeadChannels
from qvla_compiler.passes.rotate_residual_stream import RotateResidualStream
from qvla_compiler.passes.round_weights import HessianObserver, RoundWeights, weight_only_block
from qvla_compiler.passes.select_linears import SelectLinears
from qvla_compiler.passes.smooth_linear_inputs import SmoothLinearInputs
from qvla_compiler.passes.split_gemm import SplitGemm


@dataclasses.dataclass
class CompileResult:
    model: ir.Model
    report: dict

    @property
    def left_float(self) -> list[str]:
        """Selected linears not on an integer kernel, less those --cpu's kernel table runs float."""
        return [l["name"] for l in self.report["layers"] if l["quantized"] and not l["on_integer_kernel"]
                and (l.get("kernel_choice") or {}).get("form") != "float"]


class Pipeline(ir.passes.PassManager):
    """The passes in order, checked once at construction; an error raised in a pass reaches the
    caller as itself (a bad input: one line on the CLI), not wrapped in the pass manager's."""

    def __init__(self, passes: list[ir.passes.PassBase]):
        check_order(passes)
        super().__init__(passes, steps=1, early_stop=False)

    def __call__(self, model: ir.Model) -> ir.passes.PassResult:
        try:
            return super().__call__(model)
        except ir.passes.PassError as exc:
            cause = exc
            while isinstance(cause, ir.passes.PassError) and cause.__cause__ is not None:
                cause = cause.__cause__
            raise cause from None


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


def analysis_passes(results: Results) -> list[ir.passes.PassBase]:
    """Fix inputs, normalize, find roles and what they may have missed: what `analyze` runs."""
    return [
        FixInputs(results),
        *normalization_passes(),
        # Before the roles: a conversion may rebuild the graph, and every later pass holds its nodes.
        ConvertOpset(results, 21, when=needs_opset_21),
        FindLayerRoles(results),
        CheckCoverage(results),
    ]


def quantization_passes(results: Results) -> list[ir.passes.PassBase]:
    config, calibrated = results.config, results.buffer is not None
    sites = calibrated and (config.atm or config.ohb)
    observers = [*([ActivationRanges()] if config.act_bits else []),
                 *([HessianObserver()] if config.weights == "gptq" else []),
                 *([TeacherObserver()] if sites else []),
                 *([FloatReferenceObserver()] if config.layer_error and calibrated else []),
                 *([LinearRowsObserver()] if reads_rows(config) else [])]  # M per linear for --cpu's table
    return [
        SelectLinears(results),
        # exact-in-float rewrites before rounding; each decides from the buffer and records why
        RotateResidualStream(results), SmoothLinearInputs(results), RotateHeadChannels(results),
        *([FindAttentionSites(results)] if sites else []),
        CalibrateFloatModel(results, observers),
        SplitGemm(results),
        RoundWeights(results),
        InsertQdq(results),
        *([FoldAttentionTemperature(results)] if sites and config.atm else []),
        *([FoldOutputBalance(results)] if sites and config.ohb else []),
        *([MeasureLayerError(results)] if config.layer_error and calibrated else []),
        *([LowerOrtCpu(results)] if config.target == "ort-cpu" else []),
        *([FuseOrtKernels(results)] if config.fuses else []),
        ir.passes.common.RemoveUnusedNodesPass(),
        ir.passes.common.TopologicalSortPass(),
    ]


def compile_inputs(buffer: CalibrationBuffer | None, config: QuantConfig, overrides=(), noise_input: str | None = None,
                   fixed_inputs=None) -> CompileInputs:
    # the passes read one concrete choice (weight rounding, activation clip), never "auto"
    return CompileInputs(config.resolved_for(buffer is not None), buffer, tuple(overrides), noise_input, fixed_inputs)


def run_pipeline(model: ir.Model, inputs: CompileInputs) -> CompileResult:
    """The pipeline on `model` (rewritten in place) and the compile report."""
    start = time.perf_counter()
    nodes_before = model.graph.num_nodes()
    results = Results(inputs)
    Pipeline([*analysis_passes(results), *quantization_passes(results)])(model)
    report = _report(model, results)
    report.update(results.report(), transforms=results[Selection].transforms)
    report.update(nodes_before=nodes_before, nodes_after=model.graph.num_nodes(), compile_seconds=round(time.perf_counter() - start, 3))
    return CompileResult(model, report)


def analyze(model: ir.Model, inputs: CompileInputs) -> Results:
    """The analysis passes alone (the model normalized in place: exact rewrites, no value changes)."""
    results = Results(inputs)
    Pipeline(analysis_passes(results))(model)
    return results


def needs_opset_21(model: ir.Model, config: QuantConfig) -> bool:
    """INT4 tensors and blocked DequantizeLinear exist from opset 21 on, float16/bfloat16 scales
    of QuantizeLinear/DequantizeLinear from 19 (21 then: one version for every form). Both targets
    pass through the QDQ form, which ORT runs for the ATM/OHB student statistics before lowering."""
    low_precision = bool(graph_float_types(model) - {ir.DataType.FLOAT})
    return (config.weight_bits == 4 or config.act_bits == 4 or config.weight_block > 0 or config.kept_float_weights == "int4"
            or (low_precision and opset_version(model) < 19))


def _report(model: ir.Model, results: Results) -> dict:
    config, roles, selection = results.config, results[Roles], results[Selection]
    act_scales = results.get(ActivationScales).scales if ActivationScales in results else {}
    lowering = results.get(LoweringRecord) or LoweringRecord({})
    layer_error = results.get(LayerErrors).errors if LayerErrors in results else {}
    chosen, rest = {id(l) for l in selection.selected}, {id(l) for l in selection.weight_only}
    kernels = kernels_in_ort(model, census_names(model, roles.layers, roles.outputs))
    entries = []
    for l in roles.layers:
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
            "act_scale": act_scales.get(l.node.name) if q else None,
            "kernel": kernel, "on_integer_kernel": kernel in INTEGER_KERNELS,
            **({"not_lowered": lowering.not_lowered[l.node.name]} if l.node.name in lowering.not_lowered else {}),
            **({"kernel_choice": lowering.kernel_choice(l.node.name)} if l.node.name in lowering.choices else {}),
            **(layer_error.get(l.node.name, {}) if q else {}),
        })
    sel = [e for e in entries if e["quantized"]]
    rest_entries = [e for e in entries if e["weight_only"]]
    roles_count = defaultdict(int)
    for e in entries:
        roles_count[f"{e['region']}/{e['role']}"] += 1
    return {
        # the auto options (None) as this compile resolved them
        "config": dataclasses.asdict(config) | {"weight_qmax": config.weight_qmax, "rotate_heads": config.rotate_heads},
        "layers": entries,
        "roles": dict(sorted(roles_count.items())),
        "coverage": coverage_section(results),
        "census": {
            "linears": len(entries),
            "selected": len(sel),
            "on_integer_kernel": sum(e["on_integer_kernel"] for e in sel),
            "weight_only": len(rest_entries),
            "weight_only_on_integer_kernel": sum(e["on_integer_kernel"] for e in rest_entries),
            "float_on_integer_kernel": sum(e["on_integer_kernel"] for e in entries
                                           if not e["quantized"] and not e["weight_only"]),
            # quantized linears --cpu's kernel table runs as a float MatMul on their dequantized values
            "float_by_kernel_table": sum((e.get("kernel_choice") or {}).get("form") == "float" for e in entries),
        },
    }
