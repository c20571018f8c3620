"""Specialize what a deployment fixes: graph inputs become constants, and what depends on them folds.

A multi-embodiment policy (GR00T N1.5) reads its per-embodiment weights as Gather(W_all[E, K, N],
embodiment_id): a linear whose weight is an activation, which no quantizer touches, and E copies of
it in the file. A robot runs one embodiment. With the input fixed,

    W = Gather(W_all, id)     folds to one constant (K, N): an ordinary linear the layout can quantize,

and W_all, no longer read, leaves the model. The constant holds one sample (a batch of 1: the same
value for every sample), so where the graph read the batch size off the fixed input (the exporter
takes a symbolic dim from any input that carries it: GR00T expands its future tokens to
Shape(embodiment_id)), the Shape reads it off another input with the same symbolic dim instead,
and the model keeps running at any batch. Only the nodes downstream of the fixed inputs fold
(onnxscript's constant folder, without its size limits for those nodes), so the rest of the graph is
exactly as exported. The folded model must give the original's outputs on feeds whose fixed inputs
hold the value: on a compile (FixInputs) it is checked on the calibration buffer (`check_on_buffer`),
and the buffer loses the fixed inputs (`buffer_without`); FixInputsPass is the fold alone.

    qvla-compile model.onnx --fix-input embodiment_id=3 --calib buffer.npz -o out.onnx
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import onnx_ir as ir
import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as ort_errors
from onnxscript.optimizer import fold_constants

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir import graph as g
from qvla_compiler.core.probes import make_session
from qvla_compiler.ir.build import opset_version
from qvla_compiler.ir.results import CompileInputs, CompilePass, FixedInputsRecord

_NO_LIMIT = 2**62
_TOLERANCE = 1e-5


def parse_fixed_inputs(items: list[str], model: ir.Model) -> dict[str, np.ndarray]:
    """NAME=V[,V...] per item -> {name: array in the input's dtype and shape} (symbolic dims -> 1)."""
    inputs = {v.name: v for v in model.graph.inputs if v.name not in model.graph.initializers}
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name or not text:
            raise QvlaInputError(f"--fix-input expects NAME=VALUE[,VALUE...], got {item!r}")
        if name not in inputs:
            raise QvlaInputError(f"--fix-input {name}: not an input of the model (inputs: {', '.join(inputs)})")
        value = inputs[name]
        dtype = value.dtype.numpy() if value.dtype is not None else np.float32
        try:
            numbers = np.array([float(t) for t in text.split(",")])
        except ValueError:
            raise QvlaInputError(f"--fix-input {name}: {text!r} is not a comma-separated list of numbers") from None
        if not np.isfinite(numbers).all():
            raise QvlaInputError(f"--fix-input {name}: {text!r} holds a value that is not a finite number")
        if np.issubdtype(dtype, np.integer):
            info = np.iinfo(dtype)
            if (numbers != np.round(numbers)).any() or numbers.min() < info.min or numbers.max() > info.max:
                raise QvlaInputError(f"--fix-input {name}: {text!r} are not all {np.dtype(dtype).name} values "
                                     "(the input's type)")
        flat = numbers.astype(dtype)
        dims = [] if value.shape is None else [d if isinstance(d, int) else None for d in value.shape]
        shape = [d if d is not None else 1 for d in dims]
        if len([d for d in dims if d is None]) == 1 and len(dims) == 1:
            shape = [flat.size]  # a 1-D input of symbolic length: as many values as given
        if int(np.prod(shape)) != flat.size:
            raise QvlaInputError(f"--fix-input {name}: {flat.size} value(s) for an input of shape "
                                 f"{[d if d is not None else '?' for d in dims]}")
        out[name] = flat.reshape(shape)
    return out


class FixInputsPass(ir.passes.InPlacePass):
    """Replace the named graph inputs by constants and fold the nodes that depend on them."""

    def __init__(self, values: Mapping[str, np.ndarray]):
        super().__init__()
        self.values = dict(values)
        self.folded_nodes = 0
        self.squeezed = 0
        self.shapes_redirected = 0

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        if not self.values:
            return ir.passes.PassResult(model, modified=False)
        graph = model.graph
        fixed = [v for v in graph.inputs if v.name in self.values]
        opset = opset_version(model)
        self.shapes_redirected = sum(_redirect_shapes(graph, v, opset) for v in fixed)
        for value in fixed:
            graph.inputs.remove(value)
            value.const_value = ir.tensor(self.values[value.name], name=value.name)
            value.shape = ir.Shape(self.values[value.name].shape)
            graph.register_initializer(value)
        downstream = set(g.reachability(graph, {v: 1 for v in fixed}))
        nodes_before = graph.num_nodes()
        fold_constants(model, input_size_limit=_NO_LIMIT, output_size_limit=_NO_LIMIT,
                       should_fold=lambda node: any(o in downstream for o in node.outputs))
        ir.passes.common.RemoveUnusedNodesPass()(model)
        self.folded_nodes = nodes_before - graph.num_nodes()
        self.squeezed = _squeeze_gathered_weights(graph)
        return ir.passes.PassResult(model, modified=True)


class FixInputs(CompilePass):
    """--fix-input on a compile: the fold, checked on the buffer, and the buffer without the fixed
    inputs for every later pass; the values and fold counts go to the report (`fixed_inputs`)."""

    reads = (CompileInputs,)
    writes = (CompileInputs, FixedInputsRecord)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        inputs = self.results.inputs
        if not inputs.fixed_inputs:
            return ir.passes.PassResult(model, modified=False)
        values, buffer = inputs.fixed_inputs, inputs.buffer
        original = model.clone() if buffer is not None else None
        fold = FixInputsPass(values)
        result = fold(model)
        if buffer is not None:
            buffer = buffer_without(buffer, values)
            check_on_buffer(original, model, buffer, values)
        self.results.put(dataclasses.replace(inputs, buffer=buffer))
        self.results.put(FixedInputsRecord({"fixed_inputs": {
            "values": {k: v.reshape(-1).tolist() for k, v in values.items()},
            "folded_nodes": fold.folded_nodes, "shapes_redirected": fold.shapes_redirected}}))
        return result


def _redirect_shapes(graph: ir.Graph, value: ir.Value, opset: int) -> int:
    """Shape(value) -> the same dims read off the other graph inputs that carry them (symbolic dims
    by name; static dims as constants); Size(value) -> their product. A read whose symbolic dims no
    other input carries is left: the constant's dims are then the only ones. Returns how many
    Shape/Size nodes were redirected."""
    dims = list(value.shape) if value.shape is not None else None
    readers = [n for n in list(value.uses()) if n.node.op_type in ("Shape", "Size")]
    if dims is None or not readers:
        return 0
    carriers = {}
    for other in graph.inputs:
        for axis, dim in enumerate(other.shape or ()):
            if other is not value and isinstance(dim, ir.SymbolicDim) and dim.value is not None:
                carriers.setdefault(dim.value, (other, axis))
    pieces = []  # per axis: a factory of the nodes whose last gives that dim as a 1-element INT64
    for axis, dim in enumerate(dims):
        if isinstance(dim, int):
            pieces.append(lambda d=dim: [ir.node("Constant", [], {"value": ir.tensor(np.array([d], np.int64))})])
        elif isinstance(dim, ir.SymbolicDim) and dim.value in carriers:
            other, j = carriers[dim.value]
            pieces.append(_dim_of(other, j, opset))
        else:
            return 0
    count = 0
    for use in readers:
        node = use.node
        size = node.op_type == "Size"  # Size(v) = the product of Shape(v)
        start = 0 if size else node.attributes.get_int("start", 0)
        end = len(dims) if size else node.attributes.get_int("end", len(dims))
        chosen = pieces[slice(start, end)]  # Python's slice clamps and counts negatives from the back, as Shape does
        if not chosen:
            continue
        built = [piece() for piece in chosen]  # fresh nodes per reader
        concat = ir.node("Concat", [nodes[-1].outputs[0] for nodes in built], {"axis": 0})
        concat.outputs[0].dtype, concat.outputs[0].shape = ir.DataType.INT64, ir.Shape([len(built)])
        new = [*(n for nodes in built for n in nodes), concat]
        if size:
            new.append(ir.node("ReduceProd", [concat.outputs[0]], {"keepdims": 0}))
            new[-1].outputs[0].dtype, new[-1].outputs[0].shape = ir.DataType.INT64, ir.Shape([])
        graph.insert_before(node, new)
        node.outputs[0].replace_all_uses_with(new[-1].outputs[0])
        graph.remove(node, safe=True)
        count += 1
    return count


def _dim_of(value: ir.Value, axis: int, opset: int):
    """A factory of the nodes reading dim `axis` of `value` as a 1-element INT64 tensor: Shape's
    start/end from opset 15, Shape then Gather before."""
    if opset >= 15:
        return lambda: [ir.node("Shape", [value], {"start": axis, "end": axis + 1})]

    def nodes():
        shape = ir.node("Shape", [value])
        index = ir.node("Constant", [], {"value": ir.tensor(np.array([axis], np.int64))})
        return [shape, index, ir.node("Gather", [shape.outputs[0], index.outputs[0]], {"axis": 0})]
    return nodes


def _squeeze_gathered_weights(graph: ir.Graph) -> int:
    """A weight gathered for a batch of one folds to (1, ..., 1, K, N): MatMul broadcasts it, so
    when the activation has at least its rank the 2-D (K, N) gives the same output and makes the
    MatMul an ordinary linear. Returns how many weights were reshaped."""
    count = 0
    for node in list(graph):
        if node.op_type != "MatMul" or len(node.inputs) != 2:
            continue
        x, w = node.inputs
        tensor = g.constant_tensor(w)
        if tensor is None or w.producer() is not None or len(tensor.shape) <= 2:
            continue
        dims = list(tensor.shape)
        if any(d != 1 for d in dims[:-2]) or x is None or x.shape is None or len(x.shape) < len(dims):
            continue
        flat = ir.Value(name=f"{w.name}_2d", shape=ir.Shape(dims[-2:]), type=ir.TensorType(tensor.dtype),
                        const_value=ir.tensor(tensor.numpy().reshape(dims[-2:]), name=f"{w.name}_2d"))
        graph.register_initializer(flat)
        node.replace_input_with(1, flat)
        if not w.uses():
            graph.initializers.pop(w.name, None)
        count += 1
    return count


def buffer_without(buffer: CalibrationBuffer, values: Mapping[str, np.ndarray]) -> CalibrationBuffer:
    """The buffer less the fixed inputs; every sample of theirs must hold the fixed value."""
    arrays = dict(buffer.arrays)
    for name, value in values.items():
        if name not in arrays:
            continue
        samples = arrays.pop(name)
        flat = value.reshape(-1)
        if samples.reshape(samples.shape[0], -1).shape[1] != flat.size or not np.all(
                samples.reshape(samples.shape[0], -1) == flat[None, :]):
            raise QvlaInputError(f"--fix-input {name}: the calibration buffer holds other values of {name} than "
                                 f"{flat.tolist()}: record it for the fixed value")
    return CalibrationBuffer(arrays, buffer.fixed_batch)


def check_on_buffer(original: ir.Model, fixed: ir.Model, buffer: CalibrationBuffer, values: Mapping[str, np.ndarray],
                    samples: int = 2) -> None:
    """The folded model gives the original's outputs on buffer samples (max rel. error 1e-5)."""
    feeds = next(buffer.batches(samples))
    n = next(iter(feeds.values())).shape[0]
    if n < samples and buffer.fixed_batch is None:  # a batch of one cannot show a batch size frozen by the fold
        feeds = {k: np.concatenate([v] * samples)[:samples] for k, v in feeds.items()}
        n = samples
    full = {**feeds, **{k: np.broadcast_to(v, (n, *v.shape[1:])) if v.ndim else v for k, v in values.items()}}
    level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    want = make_session(original, level=level).run(None, {k: np.ascontiguousarray(v) for k, v in full.items()})
    session = make_session(fixed, level=level)
    try:
        got = session.run(None, feeds)
    except (ort_errors.Fail, ort_errors.InvalidArgument, ort_errors.RuntimeException) as exc:
        # e.g. the constant's batch of one concatenated with a batch of n
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise QvlaInputError(f"--fix-input: the folded model does not run at a batch of {n} ({first[:200]}): the "
                             "graph combines the fixed input with the batch in a way a constant cannot stand for; "
                             "export the model at batch 1 or without that input") from None
    for value, a, b in zip(fixed.graph.outputs, got, want):
        err = float(np.abs(np.asarray(a, np.float64) - b).max() / max(float(np.abs(b).max()), 1e-12)) if b.size else 0.0
        if not err <= _TOLERANCE:
            raise QvlaInputError(f"--fix-input changed output {value.name} by {err:.1e} (relative) on buffer samples: "
                                 "the folded model is not the original at the fixed value")
