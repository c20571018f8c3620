"""Convert the model's default-domain opset up to the version a later pass needs, and prove it.

INT4 tensors and DequantizeLinear's `block_size` exist from opset 21 on, float16/bfloat16 Q/DQ
scales from 19. A model from opset 18 on goes through onnxscript's version converter; an older one
(opset 17) through onnx's C++ version converter (onnxscript's ConvertVersionPass with fallback), with
ops that have no ONNX schema (ORT's SimplifiedLayerNormalization in the default domain) carried
across in a private domain and returned unchanged; if the C++ converter refuses anyway, onnxscript's
is tried. Neither is trusted blindly:

    the converted model must load in ONNX Runtime and give the original's outputs
    (max |y' - y| / max |y| <= 1e-5) on calibration samples (or, without a buffer, on a
    synthetic feed when the original runs on one)

else the compile stops with one line (exit 2) naming what ORT refused (the op that did not convert)
or how far the outputs moved. Why two converters: docs/design-notes.md, *Opset conversion*.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
from onnxscript.version_converter import ConvertVersionPass, _version_converter

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.probes import make_session
from qvla_compiler.core.quiet import quiet_logger
from qvla_compiler.ir.build import opset_version
from qvla_compiler.ir.results import CompileInputs, CompilePass, OpsetConversion, Results

_CHECK_SAMPLES = 2
_TOLERANCE = 1e-5


class ConvertOpsetPass(ir.passes.InPlacePass):
    """Convert to `version`, checked in ORT on a few samples of `buffer` (else a synthetic feed);
    the opset it came from is kept in `converted_from`."""

    def __init__(self, version: int, buffer: CalibrationBuffer | None = None):
        super().__init__()
        self.version, self.buffer = version, buffer
        self.converted_from: int | None = None

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        old = opset_version(model)
        if old >= self.version:
            return ir.passes.PassResult(model, modified=False)
        feeds = self._feeds(model)
        before = _run(model, feeds) if feeds is not None else None
        # the converters report a refused conversion through logging (with a traceback): the
        # outcome is checked below instead, and a user sees one line
        carried = _hide_schemaless_ops(model)
        try:
            with quiet_logger("onnxscript"):
                ConvertVersionPass(self.version, fallback=True)(model)
                if opset_version(model) != self.version:  # the C++ converter refused: carry unknown ops over
                    _version_converter.convert_version(model, self.version)
        except Exception as exc:
            raise QvlaInputError(f"could not convert the model from opset {old} to {self.version} (needed for INT4 "
                                 f"tensors / blocked scales): {_first_line(exc)}") from exc
        finally:
            _restore_schemaless_ops(model, carried)
        if opset_version(model) != self.version:
            raise QvlaInputError(f"could not convert the model from opset {old} to {self.version}: the converter "
                                 "left it unchanged")
        # Opset 21 and its INT4 tensors need IR version 10; not every converter release raises it
        # (onnxscript 0.7.2 leaves a legacy export's IR 8, which onnx.checker then refuses).
        model.ir_version = max(model.ir_version or 0, _IR_FOR_OPSET.get(self.version, 0))
        try:
            session = make_session(model, threads=1, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)
        except Exception as exc:
            raise QvlaInputError(f"the model converted from opset {old} to {self.version} does not load in ONNX "
                                 f"Runtime: {_first_line(exc)}") from exc
        if before is not None:
            _check_finite_outputs(model, before, feeds, from_buffer=self.buffer is not None)
            after = session.run(None, feeds)
            for value, a, b in zip(model.graph.outputs, after, before):
                err = float(np.abs(a.astype(np.float64) - b).max() / max(float(np.abs(b).max()), 1e-12)) if b.size else 0.0
                if not err <= _TOLERANCE:
                    raise QvlaInputError(f"converting the model from opset {old} to {self.version} changed output "
                                         f"{value.name} by {err:.1e} (relative): not an exact conversion")
        self.converted_from = old
        return ir.passes.PassResult(model, modified=True)

    def _feeds(self, model: ir.Model) -> dict[str, np.ndarray] | None:
        """A few calibration samples, else a synthetic feed (None when the original cannot run it)."""
        if self.buffer is not None:
            return next(self.buffer.batches(_CHECK_SAMPLES))
        feeds = {}
        rng = np.random.default_rng(0)
        for value in model.graph.inputs:
            if value.name in model.graph.initializers:
                continue
            if value.shape is None or value.dtype is None:
                return None
            shape = [d if isinstance(d, int) else 1 for d in value.shape]
            dtype = value.dtype.numpy()
            feeds[value.name] = (rng.standard_normal(shape).astype(dtype) if np.issubdtype(dtype, np.floating)
                                 else np.zeros(shape, dtype))
        try:
            _run(model, feeds)
        except Exception:
            return None  # a synthetic feed the model does not accept: the load check alone
        return feeds


_IR_FOR_OPSET = {21: 10, 22: 10, 23: 11}  # onnx.helper.VERSION_TABLE: the IR version each opset came with
_CARRIED_DOMAIN = "qvla.carried"


class ConvertOpset(CompilePass):
    """On a compile: convert to `version` when `when(model, config)` holds (the forms the config
    needs exist from that opset on), checked on the buffer."""

    reads = (CompileInputs,)
    writes = (OpsetConversion,)

    def __init__(self, results: Results, version: int, when: Callable[[ir.Model, QuantConfig], bool]):
        super().__init__(results)
        self.version, self.when = version, when

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        conversion = ConvertOpsetPass(self.version, self.results.buffer)
        result = (conversion(model) if self.when(model, self.results.config)
                  else ir.passes.PassResult(model, modified=False))
        self.results.put(OpsetConversion(conversion.converted_from))
        return result


def _hide_schemaless_ops(model: ir.Model) -> int:
    """Move default-domain nodes that have no ONNX schema into a private domain; returns how many."""
    hidden = 0
    for node in ir.traversal.RecursiveGraphIterator(model.graph):
        if node.domain in ("", "ai.onnx") and not onnx.defs.has(node.op_type):
            node.domain, hidden = _CARRIED_DOMAIN, hidden + 1
    if hidden:
        model.opset_imports[_CARRIED_DOMAIN] = 1
    return hidden


def _restore_schemaless_ops(model: ir.Model, hidden: int) -> None:
    if not hidden:
        return
    for node in ir.traversal.RecursiveGraphIterator(model.graph):
        if node.domain == _CARRIED_DOMAIN:
            node.domain = ""
    model.opset_imports.pop(_CARRIED_DOMAIN, None)
    model.graph.opset_imports.pop(_CARRIED_DOMAIN, None)


def _run(model: ir.Model, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    session = make_session(model, threads=1, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)
    return [np.asarray(v, np.float64) if np.issubdtype(np.asarray(v).dtype, np.floating) else np.asarray(v)
            for v in session.run(None, feeds)]


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _check_finite_outputs(model: ir.Model, outputs, feeds: dict[str, np.ndarray], from_buffer: bool) -> None:
    """The float model's own outputs on the check's samples are finite, else the samples are the
    problem (values the model overflows on), not the conversion: say which input holds what."""
    for value, out in zip(model.graph.outputs, outputs):
        if out.size and not np.isfinite(out).all():
            floats = {k: v for k, v in feeds.items() if np.issubdtype(v.dtype, np.floating) and v.size}
            name = max(floats, key=lambda k: float(np.abs(floats[k].astype(np.float64)).max())) if floats else None
            held = f"; its largest input value is {float(np.abs(floats[name]).max()):.3g} in {name!r}" if name else ""
            source = "the calibration buffer's first samples" if from_buffer else "a synthetic input"
            raise QvlaInputError(f"the float model's output {value.name} is not finite on {source}{held}: "
                                 "the model overflows on these values")
