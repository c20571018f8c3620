"""What the passes of one compile hand each other: typed results, and the passes that name them.

A compile pass (`CompilePass`) declares the results it `reads` and the ones it `writes` (a class
attribute each, result types below). Results live in one `Results` store per compile, one value
per type; `CompilePass.requires` fails before `call` when a result it reads is absent, and
`check_order` fails at pipeline construction when a pass reads a result no earlier pass writes,
so a wrong order is an error at startup, not a `KeyError` in the middle of a compile. `optional`
results are read when present (OHB uses ATM's student statistics if ATM ran, else measures its
own). A pass that writes a type already in the store updates it (the lowering repoints a linear's
output tensor in `Roles`); every writer is named in its declaration.

The compile's inputs (`CompileInputs`: config, buffer, overrides, noise input) are in the store
from the start. `Results.report()` merges each result's `report_entries()` in the order written:
the compile report's sections come from the results that own them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TypeVar

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.kernel_choice import KernelChoice
from qvla_compiler.core.quant_math import QuantizedWeight
from qvla_compiler.ir.attention_sites import ScaleStats, Sites
from qvla_compiler.ir.linear import LinearLayer

R = TypeVar("R")


class Result:
    """A typed result: a dataclass that may add sections to the compile report."""

    def report_entries(self) -> dict:
        return {}


@dataclasses.dataclass(frozen=True)
class CompileInputs(Result):
    config: QuantConfig  # resolved: the passes read one concrete choice, never "auto"
    buffer: CalibrationBuffer | None = None
    overrides: Sequence[tuple[str, str]] = ()
    noise_input: str | None = None
    fixed_inputs: Mapping[str, np.ndarray] | None = None  # --fix-input: folded by FixInputs first


@dataclasses.dataclass
class OpsetConversion(Result):
    converted_from: int | None = None  # the export's opset, when ConvertOpset converted it


@dataclasses.dataclass
class Roles(Result):
    """Every linear with its role and region (FindLayerRoles), and the tensor holding its output
    per node name (rewrites keep that name; the lowering points it past a boundary Cast)."""
    layers: list[LinearLayer]
    outputs: dict[str, str]

    def replace(self, old: LinearLayer, new: LinearLayer) -> None:
        """A rewrite that rebuilt a linear's nodes (Gemm -> MatMul + Add) records the new ones."""
        self.layers = [new if l is old else l for l in self.layers]


@dataclasses.dataclass
class Selection(Result):
    """What the layout quantizes (SelectLinears), read live from the roles (a split Gemm is the
    MatMul it became), and one record per selected linear of what reparameterization did."""
    roles: Roles
    config: QuantConfig
    transforms: dict[str, dict]

    @classmethod
    def of(cls, roles: Roles, config: QuantConfig) -> Selection:
        """The layout's selection with a transforms record opened per selected linear."""
        selection = cls(roles, config, {})
        selection.transforms.update({l.name: {"smoothed": False, "rotated": False} for l in selection.selected})
        return selection

    @property
    def selected(self) -> list[LinearLayer]:
        """The linears the layout quantizes, in graph order (less the weights kept float)."""
        kept = set(self.config.kept_float)
        return [l for l in self.roles.layers if self.config.selects(l.region, l.role) and l.weight_key not in kept]

    @property
    def weight_only(self) -> list[LinearLayer]:
        """The linears quantized weight-only (--kept-float-weights, --attention-weights), in graph
        order: linears the layout leaves float, less the weights kept float on purpose, those a
        selected linear shares, and those with K < 16 (below MatMulNBits' smallest block)."""
        config = self.config
        if config.kept_float_weights == "float" and config.attention_weights == "float":
            return []
        selected = self.selected
        chosen, skip = {id(l) for l in selected}, {l.weight_key for l in selected} | set(config.kept_float)
        return [l for l in self.roles.layers if id(l) not in chosen and l.weight_key not in skip and l.in_features >= 16
                and config.weight_only_bits(l.region, l.role) is not None]

    @property
    def weight_quantized(self) -> list[LinearLayer]:
        """Every linear whose weight is quantized: the selection, then the weight-only rest."""
        return [*self.selected, *self.weight_only]


@dataclasses.dataclass
class Coverage(Result):
    gaps: list  # passes/check_coverage.py Gap records


@dataclasses.dataclass
class AttentionSites(Result):
    """The action head's attention sites ATM and OHB compare (ir/attention_sites.py)."""
    sites: Sites


@dataclasses.dataclass
class TeacherStats(Result):
    """The float model's logit std per head and O output RMS at the attention sites."""
    stats: ScaleStats


@dataclasses.dataclass
class StudentStats(Result):
    """The QDQ model's statistics at the sites after the last fold that measured them."""
    stats: ScaleStats


@dataclasses.dataclass
class ActivationScales(Result):
    scales: dict[str, float]  # static activation scale per selected MatMul node name


@dataclasses.dataclass
class QuantizedWeights(Result):
    """Each quantized weight rounded once (weight key -> its integer weight and scales), and the
    report entry of the rounding (GPTQ's Hessian groups)."""
    weights: dict[str, QuantizedWeight]
    entries: dict = dataclasses.field(default_factory=dict)

    def report_entries(self) -> dict:
        return dict(self.entries)


@dataclasses.dataclass
class FloatReference(Result):
    """--layer-error: the float model as calibrated and the float (K, N) weights per weight key."""
    model: ir.Model
    weights: dict[str, np.ndarray]


@dataclasses.dataclass
class OutputGains(Result):
    """The factor ATM and OHB folded into each weight's output channels (weight key -> (N,))."""
    gains: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def record(self, factors: dict[str, np.ndarray]) -> None:
        for key, factor in factors.items():
            self.gains[key] = self.gains.get(key, 1.0) * np.asarray(factor, np.float64)


@dataclasses.dataclass
class ReportSection(Result):
    """A pass's own report entries (ATM's alphas, OHB's betas, the fusions, the dtypes, ...)."""
    entries: dict

    def report_entries(self) -> dict:
        return dict(self.entries)


class AtmRecord(ReportSection):
    pass


class OhbRecord(ReportSection):
    pass


class DtypeRecord(ReportSection):
    """The report's `dtype`: the float types the quantized linears compute in (InsertQdq),
    the Casts at kernel boundaries (the lowering)."""


@dataclasses.dataclass
class LinearRows(Result):
    """Rows per sample (M of one call at batch 1) of each weight-quantized linear whose input the
    float run over the buffer saw, per MatMul node name; None where it did not scale with the
    batch alike in every run (passes/lower_ort_cpu.py's LinearRowsObserver)."""
    rows: dict[str, int | None]


@dataclasses.dataclass
class LoweringRecord(Result):
    not_lowered: dict[str, str]  # linear node name -> why the lowering left its QDQ form (report: per layer)
    # linear node name -> the kernel the lowering chose (--cpu's table) and the rows it looked up
    choices: dict[str, KernelChoice] = dataclasses.field(default_factory=dict)
    rows: dict[str, int | None] = dataclasses.field(default_factory=dict)

    def kernel_choice(self, name: str) -> dict | None:
        """The report's `kernel_choice` of one linear (None: the lowering did not choose one)."""
        choice = self.choices.get(name)
        return None if choice is None else {"form": choice.form, "reason": choice.reason, "rows": self.rows.get(name)}


class FusionRecord(ReportSection):
    pass


@dataclasses.dataclass
class LayerErrors(Result):
    errors: dict[str, dict]  # MatMul node name -> {"sqnr_db", "local_sqnr_db"}


class FixedInputsRecord(ReportSection):
    pass


class Observer:
    """What one transform wants from the float model's run over the buffer (CalibrateFloatModel):
    `start` names the tensors to probe, `update` sees each batch's values, `finish` writes the
    result. `prepare` (optional) rewrites the probe session's copy of the graph (ir/attention_sites:
    fused attention expanded so its logits are visible)."""

    reads: tuple[type, ...] = ()
    writes: tuple[type, ...] = ()
    prepare: Callable[[ir.Graph], None] | None = None

    def start(self, model: ir.Model, results: "Results") -> list[str]:
        return []

    def update(self, values: dict[str, np.ndarray]) -> None:
        pass

    def finish(self, results: "Results") -> None:
        pass


class MissingResult(LookupError):
    pass


class Results:
    """One value per result type, in the order written."""

    def __init__(self, inputs: CompileInputs):
        self._values: dict[type, Result] = {CompileInputs: inputs}

    def __contains__(self, kind: type) -> bool:
        return kind in self._values

    def __getitem__(self, kind: type[R]) -> R:
        try:
            return self._values[kind]
        except KeyError:
            raise MissingResult(f"no {kind.__name__} result: no earlier pass wrote it") from None

    def get(self, kind: type[R]) -> R | None:
        return self._values.get(kind)

    def put(self, value: Result) -> None:
        self._values[type(value)] = value

    def setdefault(self, default: R) -> R:
        """The stored result of `default`'s type, else `default`, stored (a result several passes add to)."""
        return self._values.setdefault(type(default), default)

    @property
    def inputs(self) -> CompileInputs:
        return self._values[CompileInputs]

    @property
    def config(self) -> QuantConfig:
        return self.inputs.config

    @property
    def buffer(self) -> CalibrationBuffer | None:
        return self.inputs.buffer

    def report(self) -> dict:
        out: dict = {}
        for value in self._values.values():
            out.update(value.report_entries())
        return out


class CompilePass(ir.passes.InPlacePass):
    """A pass over one compile: reads and writes results in `results` as it declares."""

    reads: tuple[type, ...] = ()
    optional: tuple[type, ...] = ()
    writes: tuple[type, ...] = ()

    def __init__(self, results: Results):
        super().__init__()
        self.results = results

    def requires(self, model: ir.Model) -> None:
        missing = [kind.__name__ for kind in self.reads if kind not in self.results]
        if missing:
            raise ir.passes.PreconditionError(f"{type(self).__name__} reads {', '.join(missing)}, which no earlier pass wrote")


class PipelineOrderError(ValueError):
    pass


def check_order(passes: Iterable[ir.passes.PassBase], available: Iterable[type] = (CompileInputs,)) -> None:
    """Every result a compile pass reads is written by an earlier pass (or is available)."""
    have = set(available)
    for p in passes:
        reads, writes = getattr(p, "reads", ()), getattr(p, "writes", ())
        missing = [kind.__name__ for kind in reads if kind not in have]
        if missing:
            raise PipelineOrderError(f"{type(p).__name__} reads {', '.join(missing)}, which no earlier pass writes")
        have.update(writes)
