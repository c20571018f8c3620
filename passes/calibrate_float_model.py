"""One run of the float model over the calibration buffer, feeding every transform's observer.

Run on the model as reparameterization left it (smoothed, rotated), before any QDQ. Each
transform that needs float statistics contributes an `Observer` (qvla_compiler.ir.results): the
static activation ranges (passes/insert_qdq.py), GPTQ's Hessians (passes/round_weights.py), the
teacher's statistics at the attention sites ATM and OHB compare (passes/find_attention_sites.py),
the float reference of --layer-error (passes/measure_layer_error.py). The pipeline names the
observers; this pass unions their probes into one ORT session at the basic level (no fusion may
swallow a probed value), streams each batch to every observer and lets each write its result.
The model is not changed. A pass that needs the model after a later rewrite runs its own pass
over the buffer (ATM's and OHB's student, GPTQ's later Hessian groups, the layer error).
"""

from __future__ import annotations

from collections.abc import Sequence

import onnx_ir as ir

from qvla_compiler.core.probes import run_with_probes
from qvla_compiler.ir.results import CompileInputs, CompilePass, Observer, Results


class CalibrateFloatModel(CompilePass):
    def __init__(self, results: Results, observers: Sequence[Observer]):
        super().__init__(results)
        self.observers = list(observers)
        # what this pass reads and writes is what its observers do
        self.reads = tuple(dict.fromkeys([CompileInputs, *(k for o in self.observers for k in o.reads)]))
        self.writes = tuple(dict.fromkeys(k for o in self.observers for k in o.writes))

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        buffer = self.results.buffer
        if buffer is None or not self.observers:
            return ir.passes.PassResult(model, modified=False)
        probes = {id(o): o.start(model, self.results) for o in self.observers}
        prepares = [o.prepare for o in self.observers if o.prepare is not None]

        def prepare(graph: ir.Graph) -> None:
            for step in prepares:
                step(graph)

        def observe(values) -> None:
            for o in self.observers:
                o.update(values)

        names = list(dict.fromkeys(n for o in self.observers for n in probes[id(o)]))
        if names:
            run_with_probes(model, names, buffer, self.results.config.calib_batch, observe,
                            prepare=prepare if prepares else None)
        for o in self.observers:
            o.finish(self.results)
        return ir.passes.PassResult(model, modified=False)
