"""What to quantize and how: one validated dataclass per compile.

`bits` names the scheme the way the paper does (W4A8 = int4 weights, int8 activations; A16 means
weight-only). `layout` selects linears by (region, role) as found from the graph, METHOD.md's
selective layout being the default: every backbone linear plus the action head's MLPs, while the
action head's attention projections q/k/v/o stay floating point.
"""

from __future__ import annotations

import dataclasses
import functools
import math

from qvla_compiler.core import cpu
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.kernel_choice import CLASSES
from qvla_compiler.core.quant_math import ACT_CLIPS

BITS = ("w4a8", "w8a8", "w4a4", "w4a16", "w8a16")
LAYOUTS = ("llm+dit-mlp", "llm", "dit-mlp", "all")
TARGETS = ("ort-cpu", "qdq")
WEIGHT_BLOCKS = (0, 32, 64, 128)
ROTATE_BLOCKS = (16, 32, 64, 128)  # Hadamard block sizes (a power of two dividing the head dim)
# The CPU the compiled model is for: the class whose kernel table (qvla_compiler/data/kernel_tables)
# picks each linear's ORT kernel. Only x86 CPUs with an int8 dot product (AVX512-VNNI, AVX-VNNI,
# AMX-INT8) or ARM run ORT's U8S8 GEMM without int16 saturation; "generic" is any x86 CPU. No
# "auto": the bytes would depend on the machine that compiles, not on the command.
CPUS = CLASSES
_SATURATING_CPUS = {"generic", "avx2", "avx512"}
ATTENTION_ROLES = ("q", "k", "v", "o")
# Weight-only quantization of what the layout leaves float (activations stay float): the action
# head's q/k/v/o (--attention-weights, a deviation from the paper's layout) and every other such
# linear (--kept-float-weights: conditioning, state/action/time projections, the vision tower).
KEPT_FLOAT_WEIGHTS = ("float", "int8", "int4")
ATTENTION_WEIGHTS = ("float", "int8")
PREFER = ("speed", "memory")
# what --fuse may apply, by the kernel it emits (qvla_compiler/ir/ort_fusion_kinds.py: which fusions each is)
FUSION_KINDS = ("norm", "gelu", "rotary", "attention", "sdpa-as-mha")
AUTO_FUSIONS = FUSION_KINDS[:4]  # sdpa-as-mha measured slower than the unfused attention (ort_fusion_kinds.py)
WEIGHT_METHODS = ("rtn", "gptq")  # how weights are rounded onto the grid (core/quant_math, core/gptq)

# (region, role) pairs each layout quantizes. Roles "other" (embeddings, input/output projections,
# adaLN modulation, heads) and the vision/io regions always stay float.
_LAYOUT_SELECTION = {
    "llm": {("llm", r) for r in (*ATTENTION_ROLES, "mlp")},
    "dit-mlp": {("action", "mlp")},
    "all": {("llm", r) for r in (*ATTENTION_ROLES, "mlp")} | {("action", r) for r in (*ATTENTION_ROLES, "mlp")},
}
_LAYOUT_SELECTION["llm+dit-mlp"] = _LAYOUT_SELECTION["llm"] | _LAYOUT_SELECTION["dit-mlp"]


@functools.cache
def u8s8_saturates() -> bool:
    """Whether *this* CPU is x86 without VNNI/AMX-INT8, where ORT's U8S8 GEMM saturates int16 pairs
    (benchmarks record it; a compile never reads it: its output depends on `cpu`, not on the host)."""
    return cpu.is_x86() and bool(cpu.cpu_flags()) and not set(cpu.INT8_FLAGS) & cpu.cpu_flags()


def option(default, help: str, **argparse_kwargs):
    """A QuantConfig field that qvla-compile exposes as --field-name (qvla_compiler.cli builds the
    option from the field: its type, default, `help` and any `choices` / `metavar`)."""
    return dataclasses.field(default=default, metadata={"help": help, **argparse_kwargs})


@dataclasses.dataclass(frozen=True)
class QuantConfig:
    bits: str = option("w4a8", "weight / activation bits; A16 = weight-only", choices=BITS)
    layout: str = option("llm+dit-mlp", "which linears are quantized, by (region, role)", choices=LAYOUTS)
    weight_block: int = option(0, "0 = one scale per output channel, else blocks of this many along K",
                               choices=WEIGHT_BLOCKS)
    # None = gptq when a calibration buffer is given, else rtn (resolved_for): GPTQ lowered the
    # per-step action error and raised success at every 4-bit setting measured (docs/benchmarks.md,
    # Defaults by measurement).
    weights: str | None = option(None, "rtn: round each weight to nearest on the MSE-clipped grid; gptq: the same "
                                 "grid, rounding errors fed back through the calibration inputs' Hessian X^T X "
                                 "(default: gptq with --calib, else rtn)", choices=WEIGHT_METHODS)
    gptq_damp: float = option(0.01, "GPTQ damping: H + DAMP * mean(diag H) * I", metavar="DAMP")
    # None = half the float model's weight bytes, at least 256 MB: the compile already holds the
    # model about twice (the IR and an ORT session), so its peak stays within a small multiple of
    # the model's size, and a real-size model is not cut into a pass over the buffer per layer
    gptq_memory: float | None = option(None, "GPTQ: at most this many MB of Hessians (8 K^2 bytes per distinct "
                                       "set of inputs a weight multiplies) held at once; weights beyond it are rounded in further groups, one "
                                       "more pass over the buffer each (default: half the model's weight bytes, "
                                       "at least 256)", metavar="MB")
    act_order: bool = option(False, "GPTQ: round input rows by decreasing diag(H) (largest activations first)")
    kept_float_weights: str = option("float", "the linears the layout leaves float other than the action head's "
                                     "q/k/v/o (conditioning, state/action/time projections, vision): float, or "
                                     "weight-only int8 / int4 (activations stay float; ORT: MatMulNBits)",
                                     choices=KEPT_FLOAT_WEIGHTS)
    attention_weights: str = option("float", "the action head's q/k/v/o when the layout keeps them float: float (the "
                                    "paper's layout), or weight-only int8 (activations stay float)",
                                    choices=ATTENTION_WEIGHTS)
    prefer: str = option("speed", "ort-cpu lowering of INT4-weight A8/A4 linears: speed = ORT's int8 GEMM "
                         "(MatMulIntegerToFloat; INT4 weights widened to INT8 at load, 1 byte a weight in memory), "
                         "memory = MatMulNBits keeping them 4-bit in memory, on the same static activation grid",
                         choices=PREFER)
    fuse: bool | None = option(None, "fuse the float remainder into ONNX Runtime's CPU contrib kernels after "
                               "lowering (norms, GELU, attention core; onnxscript's ORT fusions; needs --target "
                               "ort-cpu) (default: on with --target ort-cpu, off with qdq)")
    fusions: str = option("auto", "the fusion kinds --fuse applies, comma-separated: norm, gelu, rotary, attention, "
                          "sdpa-as-mha; auto: all but sdpa-as-mha, measured slower than the attention it replaces "
                          "(docs/design-notes.md, Fusion kinds)", metavar="KINDS")
    target: str = option("ort-cpu", "qdq: canonical QuantizeLinear/DequantizeLinear for any runtime; "
                         "ort-cpu: lowered to ONNX Runtime's CPU integer kernels", choices=TARGETS)
    act_percentile: float = option(99.9, "clip activations at this percentile of |x| on the buffer", metavar="P")
    # None = by activation bits (resolved_for): mse at A8 and A16, where it lowered the per-step action
    # error and raised closed-loop success over the 99.9th percentile; percentile at A4, where mse
    # lowered the mean per-step error but succeeded 6 pp less often (docs/benchmarks.md, Defaults by measurement).
    act_clip: str | None = option(None, "how the static activation clip is chosen: mse (least expected squared "
                                  "rounding + clipping error of x, per tensor) or percentile (--act-percentile) "
                                  "(default: percentile with 4-bit activations, else mse)", choices=ACT_CLIPS)
    # Weight scale = maxabs / qmax / d, the d with least MSE wins (the official code's grid). Not an option.
    clip_divisors: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5)
    per_step_scales: bool = option(False, "one static activation scale per denoising step instead of one per layer")
    smooth: float = option(0.5, "SmoothQuant migration strength (0 = off)", metavar="ALPHA")
    # Choose alpha per layer in {0, a/4, a/2, 3a/4, a} by two-fold held-out error on the buffer
    # (passes/smooth_linear_inputs.py); False = plain SmoothQuant at alpha = a everywhere.
    smooth_heldout: bool = option(True, "choose each layer's smoothing strength in [0, ALPHA] by a held-out split of "
                                  "the buffer (--no-smooth-heldout: plain SmoothQuant at ALPHA everywhere)")
    # Block-diagonal rotation of O-projection inputs, folded into V and W_o. None = by weight bits:
    # on for 8-bit weights, off for 4-bit ones, where the rotated weights fit the int4 grid worse
    # (docs/benchmarks.md, reparameterization ablation: higher held-out error on two policies, and on the
    # earlier one a higher closed-loop action error).
    rotate: bool | None = option(None, "rotate O-projection inputs (folded into V and W_o) (default: on for 8-bit weights, "
                                 "off for 4-bit)")
    rotate_zigzag: bool = option(False, "DuQuant's zigzag permutation of each head's channels (by max|x| on the buffer) "
                                 "before the block rotation: spreads the largest over the blocks")
    rotate_block: int = option(64, "rotation block size (a power of two dividing the head size)", choices=ROTATE_BLOCKS)
    # Keep each head rotation only where it lowers the two-fold held-out layer error (O, plus V where
    # quantized; passes/rotate_head_channels.py). Off by default until measured end to end
    # (docs/benchmarks.md, reparameterization ablation).
    rotate_heldout: bool = option(False, "keep each head rotation only where it lowers a held-out split's layer error "
                                  "(off: keep every rotation --rotate makes)")
    rotate_residual: bool = option(False, "QuaRot rotation of the backbone's residual stream (folded into every "
                                   "linear around it)")
    atm: bool = option(True, "attention temperature matching on the action head's heads")
    ohb: bool = option(True, "output head balancing on the action head's O projections")
    # METHOD.md's bands; the official GR00T code used 0.02 for ATM. A drift inside the band is left
    # alone (not chased as noise); a systematic one smaller than it is then never corrected.
    atm_neutral: float = option(0.05, "ATM: alphas within this of 1 stay 1 (neutral band)", metavar="BAND")
    ohb_neutral: float = option(0.03, "OHB: betas with |log beta| below this stay 1 (neutral band)", metavar="BAND")
    keep_float: int = option(0, "keep the N weights whose own rounding error is largest float (ranked by a first "
                             "compile with --layer-error: lowest SQNR over their step copies)", metavar="N")
    error_budget: float = option(0.0, "keep float the fewest most sensitive weights (ranked as --keep-float) for which "
                                 "the relative action error on a held-out half of the buffer is at most E "
                                 "(0 = off; qvla_compiler/mixed_precision.py)", metavar="E")
    # Weight keys kept float (keep_float's choice, or the caller's); never quantized whatever the layout.
    kept_float: tuple[str, ...] = ()
    layer_error: bool = option(False, "measure each quantized linear's output error on the buffer: SQNR vs the float "
                               "model and its own rounding's SQNR (report: layers[].sqnr_db, local_sqnr_db; costs a "
                               "second copy of the model in memory and one more pass over the buffer)")
    calib_batch: int = option(8, "samples per ORT run during calibration (memory grows with it; a model exported "
                              "with a fixed batch runs at its own)", metavar="N")
    # 7-bit int8 weights (|q| <= 63) for ORT's U8S8 integer GEMM: on x86 CPUs without VNNI it sums
    # pairs of u8 x s8 products in int16 with saturation (255 * 127 * 2 > 32767), which distorts
    # W8A8 outputs; 255 * 63 * 2 fits. None = decide from `cpu` (reduce unless it has VNNI/AMX or is ARM).
    # Both targets: ORT fuses the qdq form into the same U8S8 kernels at its default level, and
    # OpenVINO's int8 GEMM saturates the same way on such CPUs (tests/test_handoff.py).
    reduce_range: bool | None = option(None, "7-bit int8 weights for ORT's U8S8 GEMM (default: from --cpu: on unless "
                                       "the target CPU has VNNI/AMX-INT8 or is ARM, where full-range weights fit)")
    # The deployment CPU, never the compiling machine's: the same command gives the same bytes anywhere.
    cpu: str = option("generic", "the CPU class the model will run on, never the compiling machine's (so no auto): "
                      "ort-cpu picks each quantized linear's kernel from that class's measured table (generic = any "
                      "x86 CPU: the integer kernel wherever the layout quantizes; amx and arm have no table yet: the "
                      "same); vnni/amx/arm allow full-range int8 weights", choices=CPUS)

    def __post_init__(self):
        for field in dataclasses.fields(self):  # NaN passes every `<` test: refuse non-finite numbers first
            values = getattr(self, field.name)
            for value in values if isinstance(values, tuple) else (values,):
                if isinstance(value, float) and not math.isfinite(value):
                    raise QvlaInputError(f"{field.name} must be a finite number, got {value}")
        for name, allowed in (("bits", BITS), ("layout", LAYOUTS), ("target", TARGETS), ("weight_block", WEIGHT_BLOCKS),
                              ("weights", (None, *WEIGHT_METHODS)), ("act_clip", (None, *ACT_CLIPS)),
                              ("kept_float_weights", KEPT_FLOAT_WEIGHTS), ("attention_weights", ATTENTION_WEIGHTS),
                              ("prefer", PREFER)):
            if getattr(self, name) not in allowed:
                raise QvlaInputError(f"{name} must be one of {', '.join(str(a) for a in allowed if a is not None)}, "
                                     f"got {getattr(self, name)!r}")
        if not 0.0 < self.gptq_damp <= 1.0:
            raise QvlaInputError(f"gptq_damp must be in (0, 1], got {self.gptq_damp}")
        if self.gptq_memory is not None and not self.gptq_memory > 0:
            raise QvlaInputError(f"gptq_memory must be > 0 MB, got {self.gptq_memory}")
        if not 50.0 < self.act_percentile <= 100.0:
            raise QvlaInputError(f"act_percentile must be in (50, 100], got {self.act_percentile}")
        if not self.clip_divisors or min(self.clip_divisors) <= 0:
            raise QvlaInputError("clip_divisors must be positive")
        if self.target == "ort-cpu" and self.act_bits == 4 and self.weight_block:
            raise QvlaInputError(
                "w4a4 with --weight-block has no ONNX Runtime CPU integer kernel; use --weight-block 0 or --target qdq"
            )
        if not 0.0 <= self.smooth <= 1.0:
            raise QvlaInputError(f"smooth must be in [0, 1], got {self.smooth}")
        if self.rotate_block not in ROTATE_BLOCKS:
            raise QvlaInputError(f"rotate_block must be one of {', '.join(map(str, ROTATE_BLOCKS))}, got {self.rotate_block}")
        if self.cpu == "auto":
            raise QvlaInputError("cpu 'auto' is refused: the compiled bytes would depend on the machine that compiles "
                                 "them; name the class of the CPU the model will run on "
                                 f"({', '.join(CPUS)}; qvla_compiler.core.kernel_choice.host_class() on that CPU)")
        if self.cpu not in CPUS:
            raise QvlaInputError(f"cpu must be one of {', '.join(CPUS)}, got {self.cpu!r}")
        if self.keep_float < 0:
            raise QvlaInputError(f"keep_float must be >= 0, got {self.keep_float}")
        # beyond these the band swallows every alpha the clip [0.8, 1.25] (beta the |log beta| <= 0.3
        # clamp) allows: the fold would be off without saying so
        for name, limit in (("atm_neutral", 0.25), ("ohb_neutral", 0.3)):
            if not 0.0 <= getattr(self, name) < limit:
                raise QvlaInputError(f"{name} must be in [0, {limit}), got {getattr(self, name)}")
        if self.fusions != "auto" and (not self.fusions or set(self.fusions.split(",")) - set(FUSION_KINDS)):
            raise QvlaInputError(f"fusions must be auto or a comma-separated list of {', '.join(FUSION_KINDS)}, "
                                 f"got {self.fusions!r}")
        if self.fusions != "auto" and not self.fuses:
            raise QvlaInputError("--fusions chooses what --fuse applies: it needs the fusions on (--target ort-cpu, "
                                 "not --no-fuse)")
        if self.fuse is True and self.target != "ort-cpu":
            raise QvlaInputError("--fuse emits ONNX Runtime contrib ops: it needs --target ort-cpu")
        if self.error_budget < 0:
            raise QvlaInputError(f"error_budget must be >= 0, got {self.error_budget}")
        if self.error_budget and self.keep_float:
            raise QvlaInputError("keep_float and error_budget both choose the weights kept float: give one")
        if self.calib_batch < 1:
            raise QvlaInputError("calib_batch must be >= 1")

    def resolved_for(self, has_buffer: bool) -> QuantConfig:
        """This config with its automatic choices made: the weight rounding (by whether a calibration
        buffer is given) and the activation clip (by the activation bits)."""
        weights = self.weights or ("gptq" if has_buffer else "rtn")
        act_clip = self.act_clip or ("percentile" if self.act_bits == 4 else "mse")
        return dataclasses.replace(self, weights=weights, act_clip=act_clip)

    @property
    def weight_qmax(self) -> int | None:
        """The weight grid's limit when narrower than the bits' own (None: the full range). Only
        W8A8 meets the saturating U8S8 GEMM: weight-only W8A16 runs DequantizeLinear + MatMul in
        the `qdq` form and MatMulNBits in ORT (accuracy level 4: its int8 products do not saturate
        on all-+127 codes at K=1024, passes/lower_ort_cpu_test.py), so 7 bits would only add rounding
        error (docs/design-notes.md, *7-bit weights*)."""
        reduce = self.cpu in _SATURATING_CPUS if self.reduce_range is None else self.reduce_range
        return 63 if reduce and self.weight_bits == 8 and self.act_bits == 8 else None

    def weight_only_bits(self, region: str, role: str) -> int | None:
        """Weight bits for a linear the layout leaves float (None: it stays float)."""
        choice = self.attention_weights if region == "action" and role in ATTENTION_ROLES else self.kept_float_weights
        return {"float": None, "int8": 8, "int4": 4}[choice]

    @property
    def fusion_kinds(self) -> tuple[str, ...]:
        """The fusion kinds FuseOrtKernels applies (``fusions`` with auto resolved)."""
        return AUTO_FUSIONS if self.fusions == "auto" else tuple(self.fusions.split(","))

    @property
    def fuses(self) -> bool:
        """Whether FuseOrtKernels runs (``fuse`` resolved by the target: ORT's contrib kernels are
        for ort-cpu only)."""
        return self.target == "ort-cpu" if self.fuse is None else self.fuse

    @property
    def rotate_heads(self) -> bool:
        """Whether O-projection inputs are rotated (``rotate`` resolved by the weight bits)."""
        return self.weight_bits == 8 if self.rotate is None else self.rotate

    @property
    def weight_bits(self) -> int:
        return int(self.bits[1])

    @property
    def act_bits(self) -> int | None:
        """Activation bits, or None for weight-only schemes (A16 = activations stay float)."""
        a = int(self.bits.split("a")[1])
        return None if a == 16 else a

    def selects(self, region: str, role: str) -> bool:
        return (region, role) in _LAYOUT_SELECTION[self.layout]
