"""Per-linear quantization error on the calibration buffer (--layer-error; --explain-error ranks it).

For each quantized linear, over every calibration sample and output element, two signal-to-
quantization-noise ratios (dB, 10 log10 of signal energy over error energy):

    sqnr_db        y_float vs y_quant: the float model (as reparameterization left it, exact in
                   float) against the quantized one at this linear's output; the error of every
                   quantized linear upstream is in it (what reaches this point of the network)
    local_sqnr_db  x_s W (+ b) vs y_quant, x_s the linear's input in the quantized model (W with
                   the output gains ATM/OHB folded into its scales): this linear's
                   own rounding of x_s and W alone, given what it really receives (a sensitivity:
                   which linears are worth keeping at higher precision)

Both come from one pass over the buffer with the float and the quantized (QDQ) model run in turn
on each batch; the quantized model runs at ORT's basic level, which executes QDQ as written (the
ort-cpu lowering computes the same integers). The float model and its weights are kept by
`FloatReferenceObserver`, one of CalibrateFloatModel's observers (the memory of a second model),
and released after the measurement.
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.core.probes import as_float32, make_session
from qvla_compiler.ir.results import (CompileInputs, CompilePass, FloatReference, LayerErrors, Observer, OutputGains,
                                      Results, Roles, Selection)


class _Energy:
    def __init__(self):
        self.signal, self.noise = 0.0, 0.0

    def add(self, ref: np.ndarray, got: np.ndarray) -> None:
        ref, got = ref.astype(np.float64), got.astype(np.float64)
        self.signal += float((ref * ref).sum())
        self.noise += float(((ref - got) ** 2).sum())

    def db(self) -> float | None:
        if self.signal == 0.0:
            return None
        return float("inf") if self.noise == 0.0 else 10.0 * float(np.log10(self.signal / self.noise))


class FloatReferenceObserver(Observer):
    """The float model as calibrated (a copy) and the float (K, N) weights of the layout's linears."""

    reads = (Selection,)
    writes = (FloatReference,)

    def start(self, model: ir.Model, results: Results) -> list[str]:
        self.model = model
        self.weights = {}
        for l in results[Selection].selected:
            w = l.weight.const_value.numpy().astype(np.float32)
            self.weights.setdefault(l.weight_key, w.T if l.transposed else w)
        return []

    def finish(self, results: Results) -> None:
        results.put(FloatReference(self.model.clone(), self.weights))
        self.model = None


class MeasureLayerError(CompilePass):
    reads = (CompileInputs, Roles, Selection, FloatReference)
    optional = (OutputGains,)
    writes = (LayerErrors, FloatReference)  # the reference is released

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        reference, config, buffer = self.results[FloatReference], self.results.config, self.results.buffer
        outputs_of = self.results[Roles].outputs
        gains = self.results.get(OutputGains) or OutputGains()
        layers = self.results[Selection].selected
        outputs = list(dict.fromkeys(outputs_of[l.node.name] for l in layers))
        sources = {l.node.name: _float_input(l) for l in layers}
        inputs = list(dict.fromkeys(v.name for v in sources.values()))
        level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        teacher = make_session(reference.model, level=level, extra_outputs=outputs)
        student = make_session(model, level=level, extra_outputs=[*outputs, *inputs])
        cumulative = {l.node.name: _Energy() for l in layers}
        local = {l.node.name: _Energy() for l in layers}
        for feeds in buffer.batches(config.calib_batch):
            ref = dict(zip(outputs, map(as_float32, teacher.run(outputs, feeds))))
            names = [*outputs, *[n for n in inputs if n not in feeds]]
            got = dict(zip(names, map(as_float32, student.run(names, feeds))))
            got.update({n: as_float32(feeds[n]) for n in inputs if n in feeds})
            for l in layers:
                y = got[outputs_of[l.node.name]]
                cumulative[l.node.name].add(ref[outputs_of[l.node.name]], y)
                own = got[sources[l.node.name].name].astype(np.float64) @ reference.weights[l.weight_key]
                own = own * gains.gains.get(l.weight_key, 1.0)  # ATM/OHB's folds (the bias has them)
                if l.bias is not None:
                    own = own + l.bias.const_value.numpy()
                local[l.node.name].add(own, y)
        self.results.put(LayerErrors({name: {"sqnr_db": cumulative[name].db(), "local_sqnr_db": local[name].db()}
                                      for name in cumulative}))
        reference.model, reference.weights = None, {}  # the copy is not needed any more
        return ir.passes.PassResult(model, modified=False)


def _float_input(layer) -> ir.Value:
    """The linear's input before its activation QuantizeLinear/DequantizeLinear pair (its own
    input when weight-only)."""
    x = layer.input
    dq = x.producer()
    if dq is not None and dq.op_type == "DequantizeLinear":
        q = dq.inputs[0].producer()
        if q is not None and q.op_type == "QuantizeLinear":
            return q.inputs[0]
    return x
