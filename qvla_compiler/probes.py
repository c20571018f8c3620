"""Run a model in ONNX Runtime with extra outputs ("probes") on intermediate values.

Calibration needs intermediate activations (inputs of linears, attention logits, O-projection
outputs). They are measured on a copy of the graph whose outputs are extended with the probed
values; the model being compiled never gains an output. Results are streamed batch by batch to a
callback so no activation of the whole buffer is ever held in memory.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.calib_buffer import CalibrationBuffer

_PROTO_LIMIT = 2**31 - 2**26


def make_session(model: ir.Model | onnx.ModelProto, threads: int = 0, optimized_path: str | None = None,
                 level: ort.GraphOptimizationLevel = ort.GraphOptimizationLevel.ORT_ENABLE_ALL) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = level
    opts.intra_op_num_threads = threads
    opts.log_severity_level = 3  # the optimized-model dump warns about hardware-specific ops; we know
    if optimized_path:
        opts.optimized_model_filepath = optimized_path
    proto = ir.serde.serialize_model(model) if isinstance(model, ir.Model) else model
    if proto.ByteSize() < _PROTO_LIMIT:
        return ort.InferenceSession(proto.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    with tempfile.TemporaryDirectory(prefix="qvla-session-") as tmp:
        path = os.path.join(tmp, "model.onnx")
        onnx.save_model(proto, path, save_as_external_data=True, location="model.onnx.data")
        return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def run_with_probes(
    model: ir.Model,
    probes: Sequence[str],
    buffer: CalibrationBuffer,
    batch_size: int,
    on_batch: Callable[[dict[str, np.ndarray]], None],
    threads: int = 0,
) -> None:
    """Call `on_batch({probe: value, ...})` for each batch of the buffer."""
    proto = ir.serde.serialize_model(model)
    existing = {o.name for o in proto.graph.output}
    for name in probes:
        if name not in existing:
            proto.graph.output.append(onnx.ValueInfoProto(name=name))  # ORT infers the type
    # Basic level only: fusions must not swallow the probed intermediate values.
    session = make_session(proto, threads, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)
    names = list(dict.fromkeys(probes))
    for feeds in buffer.batches(batch_size):
        values = session.run(names, feeds)
        on_batch(dict(zip(names, values)))
