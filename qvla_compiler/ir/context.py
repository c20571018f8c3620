"""What the passes of one compile share: the inputs, the analysis, the statistics, the report.

A pass reads what earlier passes found here and writes its own findings here, instead of handing
them back through its attributes or editing another pass's objects. In pipeline order:

    config, buffer, overrides, noise_input   the compile's inputs
    layers, outputs                          FindLayerRoles: every linear; its output tensor name
                                             (rewrites keep that name) per node name
    selected, transforms                     SelectLinears: what the layout quantizes; one record
                                             per selected linear of what reparameterization did
    coverage                                 CheckCoverage: what the roles may have missed (Gap list)
    smoothing                                SmoothActivations: lambda per smoothed linear's name
    act_scales, teacher, hessians            CalibrateActivations: static activation scale per
                                             MatMul node; the float model's ATM/OHB statistics;
                                             X^T X per weight's input set of the first
                                             group (--weights gptq; QuantizeLinears
                                             collects the other groups and frees each)
    student                                  the QDQ model's statistics after the last fold
    calibration, not_lowered                 ATM/OHB report entries; linears the lowering skipped
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.gptq import HessianAccumulator, HessianGroup
from qvla_compiler.ir.attention_sites import ScaleStats, Sites
from qvla_compiler.ir.linear import LinearLayer


@dataclasses.dataclass
class CompileContext:
    config: QuantConfig
    buffer: CalibrationBuffer | None = None
    overrides: Sequence[tuple[str, str]] = ()
    noise_input: str | None = None
    layers: list[LinearLayer] = dataclasses.field(default_factory=list)
    outputs: dict[str, str] = dataclasses.field(default_factory=dict)
    transforms: dict[str, dict] = dataclasses.field(default_factory=dict)
    coverage: list = dataclasses.field(default_factory=list)  # passes/check_coverage.py Gap records
    smoothing: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    act_scales: dict[str, float] = dataclasses.field(default_factory=dict)
    # gptq: a weight's input set (calibrate_activations.hessian_inputs) -> sum X^T X over those inputs
    hessians: dict[tuple[str, ...], HessianAccumulator] = dataclasses.field(default_factory=dict)
    # gptq: the weights rounded together and the inputs their Hessians need, within --gptq-memory
    hessian_groups: list[HessianGroup] = dataclasses.field(default_factory=list)
    sites: Sites | None = None
    teacher: ScaleStats | None = None
    student: ScaleStats | None = None
    calibration: dict = dataclasses.field(default_factory=dict)
    not_lowered: dict[str, str] = dataclasses.field(default_factory=dict)
    opset_converted_from: int | None = None  # ConvertOpset: the export's opset, when converted
    # --layer-error (passes/measure_layer_error.py): the float model as calibrated, the float
    # (K, N) weights per weight key as quantized, and the measured SQNRs per MatMul node name
    float_model: ir.Model | None = None
    float_weights: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    layer_error: dict[str, dict] = dataclasses.field(default_factory=dict)
    # ATM / OHB: the factor folded into each weight's output channels (weight key -> (N,) factors)
    output_gains: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        # the passes read one concrete choice (weight rounding, activation clip), never "auto"
        self.config = self.config.resolved_for(self.buffer is not None)

    def record_output_gains(self, factors: dict[str, np.ndarray]) -> None:
        for key, factor in factors.items():
            self.output_gains[key] = self.output_gains.get(key, 1.0) * np.asarray(factor, np.float64)

    @property
    def selected(self) -> list[LinearLayer]:
        """The linears the layout quantizes, in graph order (less the weights kept float)."""
        kept = set(self.config.kept_float)
        return [l for l in self.layers if self.config.selects(l.region, l.role) and l.weight_key not in kept]

    @property
    def weight_only(self) -> list[LinearLayer]:
        """The linears quantized weight-only (--kept-float-weights, --attention-weights), in graph
        order: linears the layout leaves float, less the weights kept float on purpose (--keep-float,
        --error-budget), those a selected linear shares, and those with K < 16 (below MatMulNBits'
        smallest block)."""
        config = self.config
        if config.kept_float_weights == "float" and config.attention_weights == "float":
            return []
        selected = self.selected
        chosen, skip = {id(l) for l in selected}, {l.weight_key for l in selected} | set(config.kept_float)
        return [l for l in self.layers if id(l) not in chosen and l.weight_key not in skip and l.in_features >= 16
                and config.weight_only_bits(l.region, l.role) is not None]

    @property
    def weight_quantized(self) -> list[LinearLayer]:
        """Every linear whose weight is quantized: the selection, then the weight-only rest."""
        return [*self.selected, *self.weight_only]

    def replace_layer(self, old: LinearLayer, new: LinearLayer) -> None:
        """A rewrite that rebuilt a linear's nodes (Gemm -> MatMul + Add) records the new ones."""
        self.layers = [new if l is old else l for l in self.layers]
        if self.sites is not None:
            for table in (self.sites.q, self.sites.o):
                table.update({k: new for k, l in table.items() if l is old})
