"""ONNX Runtime sessions on an ir.Model, optionally with extra outputs ("probes").

Calibration needs intermediate activations (inputs of linears, attention logits, O-projection
outputs). They are measured by adding the probed values to the outputs of a throwaway clone of the
graph (tensors shared, not copied), so the model being compiled never gains an output. Results are
streamed batch by batch to a callback, one batch alive at a time, so no activation of the whole
buffer is ever held in memory.

Memory: a session costs ORT's own (prepacked) weights plus one batch of activations. Before each
session the IR's weights go to files in a private temporary folder (their tensors become LazyTensors
reading them back, same values), the model is handed to ORT as external data referring to them,
constant-only nodes are listed first and each consumer gets its own weight DequantizeLinear (so each
runs right before its MatMul), and ORT's CPU memory arena is off. Values are unchanged. Why each, with
the measurements: docs/design-notes.md, *Probe sessions' memory*.

Float types. Probe values reach the callback as float32 whatever the model's float type (float16
/ bfloat16 statistics are accumulated in float32). A bfloat16 model's session runs an exact float32
copy of the graph (ORT's CPU provider has no bfloat16 MatMul/Add/..., and its Python API neither
feeds nor returns bfloat16 arrays): the session casts bfloat16 feeds (ml_dtypes.bfloat16, or the
raw 2-byte records np.load gives for a saved one) to float32 and returns float32
(qvla_compiler.core.float_types). float16 models run as they are; ORT casts where it must.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import math
import os
import re
import shutil
import uuid
import weakref
from collections.abc import Callable, Sequence

import ml_dtypes
import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.core import leftovers
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.float_types import convert_float_type, has_float_type

_INLINE_LIMIT = 1024  # smaller tensors (shapes, scalars, scales) stay in the proto for ORT's checks
_ALIGN = 64
# ONNX Runtime's own log, FATAL records only: its warnings are about things we do on purpose (the
# optimized-model dump of the census is hardware-specific), and its ERROR records repeat, in red
# beside our one line, the exception we catch and report (a fused graph that fails to run:
# "[E:onnxruntime:, sequential_executor.cc:677 ExecuteKernel] ..."). Level 3 (ERROR) still prints those.
ORT_LOG_SEVERITY = 4


def session_options() -> ort.SessionOptions:
    """Options for every ORT session qvla opens (compile and runtime): ORT's log silenced."""
    opts = ort.SessionOptions()
    opts.log_severity_level = ORT_LOG_SEVERITY
    return opts


def silence_ort_default_logger() -> None:
    """ORT's process-wide default logger at ORT_LOG_SEVERITY too: it logs for sessions opened with
    default options by other libraries' helpers (onnxscript's eager evaluator) and before any
    session exists. Process-wide, so the command lines call it, not the library."""
    ort.set_default_logger_severity(ORT_LOG_SEVERITY)


def make_session(model: ir.Model, threads: int = 0, optimized_path: str | None = None,
                 level: ort.GraphOptimizationLevel = ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
                 extra_outputs: Sequence[str] = (),
                 prepare: Callable[[ir.Graph], None] | None = None) -> ort.InferenceSession:
    """A CPU session on `model`; the model's graph and values are unchanged.

    Its weights of 1 KiB or more come back as LazyTensors reading from our files (module docstring).
    `prepare` may rewrite the session's throwaway clone of the graph before `extra_outputs` are
    looked up in it: it adds values that exist only in an expanded form of a fused node (the
    attention logits inside an Attention op, qvla_compiler.ir.fused_attention), never changing
    the values the graph already computes. A model using an op ONNX Runtime has no CPU kernel for
    is bad input: one line naming the op (QvlaInputError).
    """
    folder = _weights.path()
    _weights.back_with_files(model)
    opts = session_options()
    opts.graph_optimization_level = level
    opts.intra_op_num_threads = threads
    opts.enable_cpu_mem_arena = False
    if optimized_path:
        opts.optimized_model_filepath = optimized_path
        opts.add_session_config_entry("session.optimized_model_external_initializers_file_name",
                                      os.path.basename(optimized_path) + ".data")
    view = model.clone()
    graph = view.graph
    if prepare is not None:
        prepare(graph)
    present = {v.name for v in graph.outputs}
    by_name = {v.name: v for n in graph for v in n.outputs}
    graph.outputs.extend(by_name[n] for n in dict.fromkeys(extra_outputs) if n not in present and n in by_name)
    float32_feeds = _bfloat16_as_float32(view)
    if not optimized_path:  # census sessions never run
        _dequantize_just_in_time(graph)
    stem = os.path.join(folder, f"session-{uuid.uuid4().hex}")
    try:
        try:
            _externalize(view, stem + ".data")
            with open(stem + ".onnx", "wb") as f:
                f.write(ir.serde.serialize_model(view).SerializeToString())
        except OSError as exc:  # a full TMPDIR or a file size limit: say where
            raise OSError(exc.errno, f"{exc.strerror} (ONNX Runtime's session copy of the model)", folder) from exc
        try:
            session = ort.InferenceSession(stem + ".onnx", opts, providers=["CPUExecutionProvider"])
            return _Float32Feeds(session, float32_feeds) if float32_feeds is not None else session
        except _OrtNotImplemented as exc:
            raise QvlaInputError(_no_kernel_message(exc)) from exc
    finally:
        for suffix in (".onnx", ".data"):
            _remove(stem + suffix, os.getpid())


class _WeightFolder:
    """The private folder of weight files, one per process (a forked child makes its own)."""

    def __init__(self):
        self._path, self._pid = None, None
        self.files: weakref.WeakSet[_WeightFile] = weakref.WeakSet()

    def path(self) -> str:
        if self._pid != os.getpid():
            self._path, self._pid, self.files = leftovers.mkdtemp("qvla-weights-"), os.getpid(), weakref.WeakSet()
            atexit.register(_remove, self._path, self._pid)
        return self._path

    def back_with_files(self, model: ir.Model) -> None:
        """Move every weight of `model` of `_INLINE_LIMIT` bytes or more that is not yet read from
        one of our files into a new one, and make its tensor read from there (module docstring)."""
        moving = []
        for g in model.graphs():
            for value in g.initializers.values():
                tensor = value.const_value
                if (tensor is None or tensor.dtype == ir.DataType.STRING or tensor.nbytes < _INLINE_LIMIT
                        or _file_slice(tensor) is not None):
                    continue
                array = tensor.numpy()  # INT4 too: its unpacked array is what the IR holds
                if array.dtype.isnative:
                    moving.append((value, np.ascontiguousarray(array)))
        if not moving:
            return
        file = _WeightFile(os.path.join(self.path(), f"weights-{uuid.uuid4().hex}.bin"))
        self.files.add(file)
        with open(file.path, "wb") as f:
            for value, array in moving:
                offset = -(-f.tell() // _ALIGN) * _ALIGN
                f.seek(offset)
                f.write(array.reshape(-1).view(np.uint8).data)  # as bytes: ml_dtypes (INT4) export no buffer
                old = value.const_value
                value.const_value = ir.LazyTensor(_FileSlice(file, offset, array.dtype, array.shape), old.dtype,
                                                  old.shape, name=old.name, doc_string=old.doc_string,
                                                  metadata_props=dict(old.metadata_props))

    def remove(self) -> None:
        """Delete the folder now, not only at exit (a command stopped by SIGTERM/SIGINT); the next
        session makes a new one. Tensors still reading from it can no longer be read."""
        if self._path is not None:
            _remove(self._path, self._pid)
        self._path, self._pid, self.files = None, None, weakref.WeakSet()

    def file_bytes(self) -> int:
        total = 0
        for file in list(self.files) if self._pid == os.getpid() else ():
            with contextlib.suppress(FileNotFoundError):  # a file may go while we count
                total += os.path.getsize(file.path)
        return total


class _WeightFile:
    """One weight file; deleted when the last tensor reading from it is gone."""

    def __init__(self, path: str):
        self.path = path
        weakref.finalize(self, _remove, path, os.getpid())


@dataclasses.dataclass(frozen=True)
class _FileSlice:
    """A LazyTensor's source: a fresh read-only array read from our file on every access, so
    nothing stays resident after a pass is done with it (read-only: an in-place write would be
    lost, so it must fail)."""

    file: _WeightFile
    offset: int
    dtype: np.dtype
    shape: tuple[int, ...]

    def __call__(self) -> ir.Tensor:
        nbytes = self.dtype.itemsize * math.prod(self.shape)
        with open(self.file.path, "rb") as f:
            f.seek(self.offset)
            data = np.fromfile(f, np.uint8, count=nbytes)
        array = data.view(self.dtype).reshape(self.shape)
        array.flags.writeable = False
        return ir.Tensor(array)


def _file_slice(tensor: ir.TensorProtocol) -> _FileSlice | None:
    return tensor.raw if isinstance(tensor, ir.LazyTensor) and isinstance(tensor.raw, _FileSlice) else None


def _remove(path: str, pid: int) -> None:
    """Delete a file or folder of ours; never from a forked child, whose parent still uses it."""
    if os.getpid() != pid:
        return
    if os.path.isdir(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


_weights = _WeightFolder()

def _bfloat16_as_float32(view: ir.Model) -> set[str] | None:
    """A bfloat16 model's session computes in float32 (qvla_compiler.core.float_types: ORT's CPU
    provider has no bfloat16 MatMul/Add/..., and its Python API neither feeds nor returns bfloat16
    arrays): the clone is converted, exactly; returns the names of the inputs whose bfloat16
    feeds are cast to float32 (None: not a bfloat16 model, the session is ORT's own)."""
    if not has_float_type(view, ir.DataType.BFLOAT16):
        return None
    names = {v.name for v in view.graph.inputs if v.dtype == ir.DataType.BFLOAT16}
    convert_float_type(view, ir.DataType.BFLOAT16, ir.DataType.FLOAT)
    return names


class _Float32Feeds:
    """An ORT session on a bfloat16 model's float32 copy: `run` casts its bfloat16 feeds
    (ml_dtypes.bfloat16, or raw 2-byte records) to float32; outputs come back float32."""

    def __init__(self, session: ort.InferenceSession, names: set[str]):
        self._session, self._names = session, names

    def run(self, output_names, input_feed, run_options=None):
        feeds = {k: as_float32(v) if k in self._names else v for k, v in input_feed.items()}
        return self._session.run(output_names, feeds, run_options)

    def __getattr__(self, name):
        return getattr(self._session, name)


def as_float32(array):
    """float16 / bfloat16 arrays as float32 (exact); anything else unchanged. A 2-byte void array
    (how np.savez stores ml_dtypes.bfloat16) is read as bfloat16."""
    array = np.asarray(array)
    if array.dtype.kind == "V" and array.dtype.itemsize == 2:
        array = array.view(ml_dtypes.bfloat16)
    if array.dtype in (np.float16, ml_dtypes.bfloat16):
        return array.astype(np.float32)
    return array


_OrtNotImplemented = ort.capi.onnxruntime_pybind11_state.NotImplemented
_NO_KERNEL = re.compile(r"Could not find an implementation for (\S+?)\((\d+)\) node with name '([^']*)'")


def _no_kernel_message(exc: Exception) -> str:
    """One line for ORT's NOT_IMPLEMENTED: the op (and opset version) it has no CPU kernel for."""
    text = str(exc)
    match = _NO_KERNEL.search(text)
    if match is None:
        return f"ONNX Runtime {ort.__version__} cannot run this model on its CPU provider: {text.strip().splitlines()[0]}"
    op, version, node = match.groups()
    return (f"ONNX Runtime {ort.__version__} has no CPU kernel for {op} (opset {version}) as node {node or '<unnamed>'} "
            "uses it: qvla calibrates and lowers with ONNX Runtime, so it cannot compile this model")


def remove_weight_folder() -> None:
    """Delete this process's private folder of weight files now (qvla_compiler.core.cli_guard)."""
    _weights.remove()


def weight_file_bytes() -> int:
    """Bytes of the weight files this process holds (disk and page cache, not resident memory)."""
    return _weights.file_bytes()


def _byte_addressable(tensor: ir.TensorProtocol) -> bool:
    """Stored as ONNX raw data byte for byte like its numpy array (not INT4, not strings)."""
    return tensor.dtype != ir.DataType.STRING and tensor.dtype.bitwidth % 8 == 0


def _externalize(view: ir.Model, data_path: str) -> None:
    """Point the clone's weights at our files as external data; what is not in one yet (INT4,
    ...) of `_INLINE_LIMIT` bytes or more goes to `data_path`, the rest stays inline."""
    folder, data_name = os.path.split(data_path)
    with open(data_path, "wb") as data:
        for g in view.graphs():
            for value in g.initializers.values():
                tensor = value.const_value
                if tensor is None or tensor.dtype == ir.DataType.STRING:
                    continue
                piece = _file_slice(tensor) if _byte_addressable(tensor) else None
                where = None if piece is None else (os.path.basename(piece.file.path), piece.offset)
                if where is None and (tensor.nbytes >= _INLINE_LIMIT or isinstance(tensor, ir.ExternalTensor)):
                    where = (data_name, data.tell())
                    data.write(tensor.tobytes())
                if where is not None:
                    value.const_value = ir.ExternalTensor(where[0], where[1], tensor.nbytes, tensor.dtype,
                                                          shape=tensor.shape, name=value.name, base_dir=folder)
    for node in ir.traversal.RecursiveGraphIterator(view.graph):  # Constant values read from a file
        for name, attr in node.attributes.items():
            if attr.type == ir.AttributeType.TENSOR and isinstance(attr.value, ir.ExternalTensor):
                node.attributes[name] = ir.AttrTensor(name, ir.tensor(attr.value.numpy(), name=attr.value.name))


def _runtime_values(graph: ir.Graph) -> set[int]:
    """ids of the values that depend on a graph input (the rest are constants). A node with a
    subgraph counts as runtime: its body may read outer values that are."""
    runtime = {id(v) for v in graph.inputs if v.name not in graph.initializers}
    for node in graph:  # topological order
        if any(v is not None and id(v) in runtime for v in node.inputs) or any(
                a.type in (ir.AttributeType.GRAPH, ir.AttributeType.GRAPHS) for a in node.attributes.values()):
            runtime.update(id(o) for o in node.outputs)
    return runtime


def _dequantize_just_in_time(graph: ir.Graph) -> None:
    """Constant-only nodes first, one DequantizeLinear per consumer (module docstring)."""
    runtime = _runtime_values(graph)
    for node in [n for n in graph if n.op_type == "DequantizeLinear" and id(n.outputs[0]) not in runtime]:
        uses = [u for u in node.outputs[0].uses() if u.node.graph is graph]
        for k, use in enumerate(uses[1:], start=1):
            copy = ir.Node(node.domain, node.op_type, node.inputs, node.attributes.values(), overload=node.overload,
                           version=node.version, name=f"{node.name}/qvla_copy_{k}")
            copy.outputs[0].name = f"{node.outputs[0].name}/qvla_copy_{k}"
            copy.outputs[0].type, copy.outputs[0].shape = node.outputs[0].type, node.outputs[0].shape
            graph.insert_after(node, copy)
            use.node.replace_input_with(use.idx, copy.outputs[0])
    later = [n for n in graph if any(id(o) in runtime for o in n.outputs)]
    graph.remove(later)
    graph.extend(later)


def run_with_probes(
    model: ir.Model,
    probes: Sequence[str],
    buffer: CalibrationBuffer,
    batch_size: int,
    on_batch: Callable[[dict[str, np.ndarray]], None],
    threads: int = 0,
    prepare: Callable[[ir.Graph], None] | None = None,
) -> None:
    """Call `on_batch({probe: value, ...})` for each batch of the buffer; `prepare` as for make_session."""
    names = list(dict.fromkeys(probes))
    from_feeds = [n for n in names if n in buffer.arrays]  # a probe on a graph input is the feed itself
    computed = [n for n in names if n not in buffer.arrays]
    # Basic level only: fusions must not swallow the probed intermediate values.
    session = make_session(model, threads, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC, extra_outputs=computed,
                           prepare=prepare)
    for feeds in buffer.batches(batch_size):
        values = dict(zip(computed, session.run(computed, feeds))) if computed else {}
        values.update({n: feeds[n] for n in from_feeds})
        values = {n: as_float32(v) for n, v in values.items()}  # float16 / bfloat16 models: statistics in float32
        on_batch(values)
        del values  # the next run must not overlap this batch's outputs
