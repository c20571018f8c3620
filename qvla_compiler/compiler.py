"""The compile pipeline: roles -> selection -> calibration -> QDQ -> lowering -> census.

    layers   = find_layer_roles(model)                      structural roles and regions
    selected = layers the layout quantizes                  (config.selects(region, role))
    X W      = (X L^-1 R)(R^T L W)                          smoothing + rotation folded, exact in float
    s_x      = percentile(|x|) / qmax per activation         streamed over the calibration buffer
    W_q      = MSE-searched symmetric weights                one per stored weight (shared by steps)
    QDQ      = InsertQdqPass                                 canonical, any runtime (--target qdq)
    ATM, OHB = alpha per head into W_q, beta per layer into W_o, from teacher vs QDQ student
    ORT CPU  = LowerToOrtCpuPass                             explicit integer kernels (--target ort-cpu)

The report's census is computed from ONNX Runtime's own optimized graph, so "on an integer
kernel" is what ORT runs, not what we meant to emit.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict

import numpy as np
import onnx_ir as ir
import onnx_ir.passes.common  # noqa: F401  (registers ir.passes.common)

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.census import INTEGER_KERNELS, kernels_in_ort
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir.build import opset_version
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.passes.find_layer_roles import LayerRoleError, find_layer_roles
from qvla_compiler.passes.fold_attention_temperature import FoldAttentionTemperaturePass, HeadScale, attention_temperature
from qvla_compiler.passes.fold_output_balance import FoldOutputBalancePass, LayerGain, output_balance
from qvla_compiler.passes.insert_qdq import InsertQdqPass, LinearQuantPlan
from qvla_compiler.passes.lower_ort_cpu import LowerToOrtCpuPass
from qvla_compiler.reparameterize import reparameterize
from qvla_compiler.ir.attention_sites import ScaleStats, Sites, find_sites, measure
from qvla_compiler.ir.linear import weight_key
from qvla_compiler.core.quant_math import StreamingAbsHistogram, activation_scale, quantize_weight


@dataclasses.dataclass
class CompileResult:
    model: ir.Model
    report: dict

    @property
    def left_float(self) -> list[str]:
        return [l["name"] for l in self.report["layers"] if l["quantized"] and not l["on_integer_kernel"]]


def analyze(model: ir.Model, overrides=(), noise_input: str | None = None) -> list[LinearLayer]:
    try:
        return find_layer_roles(model, overrides, noise_input=noise_input)
    except LayerRoleError as exc:
        raise QvlaInputError(str(exc)) from exc


def no_noise_hint(model: ir.Model, layers: list[LinearLayer]) -> str:
    """Why nothing may be in the action region: no input was recognised as the noise x_t."""
    if any(l.region == "action" for l in layers):
        return ""
    names = ", ".join(str(v.name) for v in model.graph.inputs if v.name not in model.graph.initializers)
    return f"; no linear reads a noise input (none recognised among {names}): name it with --noise-input NAME"


def compile_model(model: ir.Model, buffer: CalibrationBuffer | None, config: QuantConfig, overrides=(), *,
                  noise_input: str | None = None) -> CompileResult:
    """`noise_input` names the graph input carrying the noisy action x_t (default: found from the graph)."""
    start = time.perf_counter()
    nodes_before = model.graph.num_nodes()
    if _needs_opset_21(config) and opset_version(model) < 21:
        _convert_opset(model, 21)
    # Weights stored as Constant nodes become initializers, so every pass sees one kind of constant.
    ir.passes.common.LiftConstantsToInitializersPass(lift_all_constants=False, size_limit=16)(model)
    # Exporters may fold a shared weight's Transpose once per unrolled step; identical copies are
    # merged so every step's linear sees the same weight (quantized once, one scale group).
    ir.passes.common.DeduplicateHashedInitializersPass()(model)
    layers = analyze(model, overrides, noise_input)
    # Rewrites keep each linear's final output tensor name; record it before they run.
    outputs = {l.node.name: (l.bias_add or l.node).outputs[0].name for l in layers}
    selected = [l for l in layers if config.selects(l.region, l.role)]
    if not selected:
        raise QvlaInputError(f"layout {config.layout!r} selects none of the {len(layers)} linears found"
                             + ("" if noise_input else no_noise_hint(model, layers)))
    if config.act_bits is not None and buffer is None:
        raise QvlaInputError(f"{config.bits} quantizes activations: a calibration buffer (--calib) is required")
    transforms = reparameterize(model, layers, selected, buffer, config)
    sites = find_sites(layers) if buffer is not None and (config.atm or config.ohb) else find_sites([])
    # One teacher pass: activation ranges for the scales, and the float logit/output statistics.
    hists = {l.node.inputs[0].name: StreamingAbsHistogram() for l in selected} if config.act_bits else {}
    teacher = None
    if buffer is not None:
        teacher = measure(model, sites, buffer, config.calib_batch, extra_probes=list(hists),
                          on_extra=lambda values: [hists[n].update(v) for n, v in values.items() if n in hists])
    act_scales = activation_scales(selected, hists, config) if hists else {}
    InsertQdqPass(_plan(selected, act_scales, config))(model)
    calibration = {}
    if teacher is not None and (sites.q or sites.o):
        calibration = fold_quantvla_scales(model, sites, teacher, buffer, config)
    skipped = {}
    if config.target == "ort-cpu":
        lowering = LowerToOrtCpuPass()
        lowering(model)
        skipped = lowering.skipped
    ir.passes.common.RemoveUnusedNodesPass()(model)
    ir.passes.common.TopologicalSortPass()(model)
    report = _report(model, layers, outputs, selected, act_scales, config, skipped)
    report.update(calibration, transforms=transforms)
    report.update(nodes_before=nodes_before, nodes_after=model.graph.num_nodes(), compile_seconds=round(time.perf_counter() - start, 3))
    return CompileResult(model, report)


def fold_quantvla_scales(model: ir.Model, sites: Sites, teacher: ScaleStats, buffer: CalibrationBuffer,
                         config: QuantConfig) -> dict:
    """ATM, then OHB measured with ATM applied; both fold into constants of the student."""
    report = {"atm": {}, "ohb": {}, "logit_std": {}}
    student = measure(model, sites, buffer, config.calib_batch)
    if config.atm:
        folds = [HeadScale(sites.q[k], attention_temperature(teacher.logit_std[k], student.logit_std[k])) for k in sites.q]
        FoldAttentionTemperaturePass(folds)(model)
        report["atm"] = {f.q.name: f.alpha.tolist() for f in folds}
        after = measure(model, sites, buffer, config.calib_batch)
    else:
        after = student
    for k, q in sites.q.items():
        report["logit_std"][q.name] = {"teacher": teacher.logit_std[k].tolist(), "student": student.logit_std[k].tolist(),
                                       "student_atm": after.logit_std[k].tolist()}
    if config.ohb:
        gains = [LayerGain(sites.o[k], output_balance(teacher.output_rms[k], after.output_rms[k])) for k in sites.o]
        FoldOutputBalancePass(gains)(model)
        report["ohb"] = {g.o.name: g.beta for g in gains}
    return report


def _needs_opset_21(config: QuantConfig) -> bool:
    """INT4 tensors and blocked DequantizeLinear exist from opset 21 on."""
    if config.target == "qdq":
        return config.weight_bits == 4 or config.act_bits == 4 or config.weight_block > 0
    # ort-cpu keeps int4 weights as INT4 + Cast for the int8 kernel; MatMulNBits needs nothing new.
    return config.weight_bits == 4 and config.act_bits is not None and config.weight_block == 0


def _convert_opset(model: ir.Model, version: int) -> None:
    from onnxscript import version_converter

    try:
        version_converter.convert_version(model, version)
    except Exception as exc:
        raise QvlaInputError(f"could not convert the model to opset {version} for INT4 tensors: {exc}") from exc


def activation_scales(selected: list[LinearLayer], hists: dict[str, StreamingAbsHistogram],
                      config: QuantConfig) -> dict[str, float]:
    """Static activation scale per selected MatMul node name (shared by a weight's steps unless per-step)."""
    groups: dict[str, list[LinearLayer]] = defaultdict(list)
    for l in selected:
        groups[l.node.name if config.per_step_scales else weight_key(l)].append(l)
    scales = {}
    for members in groups.values():
        merged = StreamingAbsHistogram()
        for value_name in dict.fromkeys(l.node.inputs[0].name for l in members):
            merged = merged.merge(hists[value_name])
        scale = float(activation_scale(merged.percentile(config.act_percentile), config.act_bits))
        scales.update({l.node.name: scale for l in members})
    return scales


def _plan(selected: list[LinearLayer], act_scales: dict[str, float], config: QuantConfig) -> list[LinearQuantPlan]:
    quantized = {}
    plans = []
    for layer in selected:
        key = weight_key(layer)
        if key not in quantized:
            w = layer.weight.const_value.numpy().astype(np.float32)
            quantized[key] = quantize_weight(w.T if layer.transposed else w, config.weight_bits,
                                             config.weight_block, config.clip_divisors, config.weight_qmax)
        plans.append(LinearQuantPlan(layer, quantized[key], act_scales.get(layer.node.name), config.act_bits))
    return plans


def _report(model, layers, outputs, selected, act_scales, config, skipped) -> dict:
    chosen = {id(l) for l in selected}
    kernels = kernels_in_ort(model, outputs)
    entries = []
    for l in layers:
        q = id(l) in chosen
        kernel = kernels[l.node.name]
        entries.append({
            "name": l.name, "node": l.node.name, "role": l.role, "region": l.region, "step": l.step,
            "in_features": l.in_features, "out_features": l.out_features,
            "quantized": q, "bits": config.bits if q else None,
            "weight_block": config.weight_block if q else None,
            "act_scale": act_scales.get(l.node.name) if q else None,
            "kernel": kernel, "on_integer_kernel": kernel in INTEGER_KERNELS,
            **({"not_lowered": skipped[l.node.name]} if l.node.name in skipped else {}),
        })
    sel = [e for e in entries if e["quantized"]]
    roles = defaultdict(int)
    for e in entries:
        roles[f"{e['region']}/{e['role']}"] += 1
    return {
        # the auto options (None) as this compile resolved them
        "config": dataclasses.asdict(config) | {"weight_qmax": config.weight_qmax, "rotate_heads": config.rotate_heads},
        "layers": entries,
        "roles": dict(sorted(roles.items())),
        "census": {
            "linears": len(entries),
            "selected": len(sel),
            "on_integer_kernel": sum(e["on_integer_kernel"] for e in sel),
            "float_on_integer_kernel": sum(e["on_integer_kernel"] for e in entries if not e["quantized"]),
        },
    }
