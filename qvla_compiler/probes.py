"""ONNX Runtime sessions on an ir.Model, optionally with extra outputs ("probes").

Calibration needs intermediate activations (inputs of linears, attention logits, O-projection
outputs). They are measured by temporarily adding the probed values to the graph's outputs while
the session is built; the model being compiled never keeps an output it did not have. Results are
streamed batch by batch to a callback so no activation of the whole buffer is ever held in memory.

Small models go to ORT as bytes; a model with external data or over 256 MB is written to a
temporary folder (weights as external data) and loaded from there, which keeps the compiler's
peak memory near the model's size plus ORT's own copy.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence

import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.calib_buffer import CalibrationBuffer

# Above this, sessions load from a temporary file with external data: handing ORT bytes would
# hold the model three times at once (ir tensors, the proto, its serialized bytes).
_IN_MEMORY_LIMIT = 2**28


def _needs_files(model: ir.Model) -> bool:
    total = 0
    for v in model.graph.initializers.values():
        if isinstance(v.const_value, ir.ExternalTensor):
            return True
        total += v.const_value.nbytes if v.const_value is not None else 0
    return total > _IN_MEMORY_LIMIT


def make_session(model: ir.Model, threads: int = 0, optimized_path: str | None = None,
                 level: ort.GraphOptimizationLevel = ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
                 extra_outputs: Sequence[str] = ()) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = level
    opts.intra_op_num_threads = threads
    opts.log_severity_level = 3  # the optimized-model dump warns about hardware-specific ops; we know
    if optimized_path:
        opts.optimized_model_filepath = optimized_path
        opts.add_session_config_entry("session.optimized_model_external_initializers_file_name",
                                      os.path.basename(optimized_path) + ".data")
    graph = model.graph
    current = {v.name for v in graph.outputs}
    by_name = {v.name: v for n in graph for v in n.outputs}
    added = [by_name[name] for name in dict.fromkeys(extra_outputs) if name not in current and name in by_name]
    graph.outputs.extend(added)
    try:
        if not _needs_files(model):
            data = ir.serde.serialize_model(model).SerializeToString()
            return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        with tempfile.TemporaryDirectory(prefix="qvla-session-") as tmp:
            path = os.path.join(tmp, "model.onnx")
            ir.save(model, path, external_data="model.onnx.data")
            return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    finally:
        for v in added:
            graph.outputs.remove(v)


def run_with_probes(
    model: ir.Model,
    probes: Sequence[str],
    buffer: CalibrationBuffer,
    batch_size: int,
    on_batch: Callable[[dict[str, np.ndarray]], None],
    threads: int = 0,
) -> None:
    """Call `on_batch({probe: value, ...})` for each batch of the buffer."""
    names = list(dict.fromkeys(probes))
    from_feeds = [n for n in names if n in buffer.arrays]  # a probe on a graph input is the feed itself
    computed = [n for n in names if n not in buffer.arrays]
    # Basic level only: fusions must not swallow the probed intermediate values.
    session = make_session(model, threads, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC, extra_outputs=computed)
    for feeds in buffer.batches(batch_size):
        values = dict(zip(computed, session.run(computed, feeds))) if computed else {}
        values.update({n: feeds[n] for n in from_feeds})
        on_batch(values)
