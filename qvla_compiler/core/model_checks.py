"""The checks `io_contract.validate_model` runs on a model, beyond its IR version.

check_external_lengths  every external tensor's bytes are in its data file
check_onnx              the onnx checker with full (strict) shape inference, on a copy that holds
                        no weights (`checker_copy`)
check_finite            no NaN in any float constant, no Inf in a linear's or a norm's weight
check_ops_known_to_ort  every op is one ONNX Runtime's CPU provider has

Each refusal is a QvlaInputError naming the model.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir

from qvla_compiler.core.errors import QvlaInputError

try:
    from onnxruntime.capi.onnxruntime_pybind11_state import get_all_operator_schema
except ImportError:  # a build without operator schemas: the op checks check less (below)
    get_all_operator_schema = None


def constant_tensors(model: ir.Model) -> Iterable[tuple[ir.TensorProtocol, list[ir.Node]]]:
    """Every constant tensor of the model (initializers, Constant nodes) with the nodes reading it."""
    for graph in model.graphs():
        for value in graph.initializers.values():
            if value.const_value is not None:
                yield value.const_value, [u.node for u in value.uses()]
        for node in graph:
            for attr in node.attributes.values():
                if attr.type == ir.AttributeType.TENSOR and attr.value is not None:
                    yield attr.value, [u.node for u in node.outputs[0].uses()] if node.outputs else []



# ops whose constant inputs are weights: an Inf there is a broken checkpoint, not a mask
_WEIGHT_READERS = {"MatMul", "Gemm", "Conv", "ConvTranspose", "LayerNormalization", "RMSNormalization",
                   "BatchNormalization", "InstanceNormalization", "GroupNormalization", "SimplifiedLayerNormalization",
                   "SkipLayerNormalization", "SkipSimplifiedLayerNormalization"}
_PASS_THROUGH = {"Transpose", "Reshape", "Cast", "Identity", "Unsqueeze", "Squeeze", "Flatten", "DequantizeLinear"}


def _is_weight(readers: list[ir.Node]) -> bool:
    todo, seen = list(readers), set()
    while todo:
        node = todo.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if node.op_type in _WEIGHT_READERS:
            return True
        if node.op_type == "Add" and any(i is not None and i.producer() is not None
                                         and i.producer().op_type in ("MatMul", "Gemm") for i in node.inputs):
            return True  # a linear's bias
        if node.op_type in _PASS_THROUGH and node.outputs:
            todo += [u.node for u in node.outputs[0].uses()]
    return False



def check_onnx(path: Path, model: ir.Model) -> None:
    """The onnx checker with full (strict) shape inference, on `checker_copy(model)`."""
    try:
        # inference first, so an output or value_info declared without a shape (unknown rank, which the
        # checker alone refuses) gets the inferred one; what stays shapeless is left out of the check
        inferred = onnx.shape_inference.infer_shapes(checker_copy(model), check_type=True, strict_mode=True)
        _drop_shapeless(inferred.graph)
        onnx.checker.check_model(inferred, full_check=True)
    except Exception as exc:  # ValidationError, InferenceError, ...
        message = " ".join(str(exc).split()) or type(exc).__name__
        raise QvlaInputError(f"{path} fails the ONNX checker (with shape inference): {_clip(message)}") from exc


_INLINE_FOR_CHECK = 64 * 1024  # tensors the checker's copy keeps (shape operands, small constants)


def checker_copy(model: ir.Model) -> onnx.ModelProto:
    """The model as the onnx checker should see it, built from `model` without copying its weights.

    - Weights: a main-graph initializer (or Constant node) larger than 64 KiB that is not integer
      becomes a graph input of its type and shape: shape inference needs only that, and neither a
      second parse of the file (the model's size again in memory) nor external-data paths (which
      the checker resolves against the working directory when given a proto) are needed. Small or
      integer tensors (shape operands, which shape inference reads) stay, loaded inline.
    - ONNX Runtime's own ops: a default-domain op that onnx does not define but ONNX Runtime
      registers there (SimplifiedLayerNormalization, from ORT's transformer optimizer) moves to a
      custom domain, whose ops the checker does not check; a custom domain used without an opset
      import (ORT's optimizer omits com.microsoft's) gets one. An op neither defines is refused.
    `model` is not modified (the copy is a clone sharing its tensors)."""
    view = model.clone()
    graph = view.graph
    for name, value in list(graph.initializers.items()):
        tensor = value.const_value
        if tensor is None:
            continue
        if _keep_for_check(tensor):
            if isinstance(tensor, ir.ExternalTensor):
                value.const_value = ir.tensor(np.array(tensor.numpy()), name=tensor.name)
                tensor.release()
            continue
        del graph.initializers[name]
        value.const_value = None
        value.dtype = tensor.dtype
        value.shape = ir.Shape(tensor.shape)
        if value not in graph.inputs:
            graph.inputs.append(value)
    for node in list(graph):
        attr = node.attributes.get("value")
        if node.op_type != "Constant" or node.domain not in ("", "ai.onnx") or attr is None \
                or attr.type != ir.AttributeType.TENSOR:
            continue
        tensor = attr.value
        if _keep_for_check(tensor):
            if isinstance(tensor, ir.ExternalTensor):
                node.attributes["value"] = ir.AttrTensor("value", ir.tensor(np.array(tensor.numpy()), name=tensor.name))
                tensor.release()
            continue
        out = node.outputs[0]
        stand_in = ir.Value(name=out.name, type=ir.TensorType(tensor.dtype), shape=ir.Shape(tensor.shape))
        out.replace_all_uses_with(stand_in)
        graph.outputs[:] = [stand_in if o is out else o for o in graph.outputs]
        graph.remove(node)
        out.name = None
        graph.inputs.append(stand_in)
    for sub in view.graphs():  # subgraphs' external tensors (rare): inline
        if sub is graph:
            continue
        for value in sub.initializers.values():
            if isinstance(value.const_value, ir.ExternalTensor):
                value.const_value = ir.tensor(value.const_value.numpy(), name=value.const_value.name)
    proto = ir.serde.serialize_model(view)
    ort_default_ops = _ort_default_domain_ops()
    imports = {o.domain for o in proto.opset_import}
    for node in _proto_nodes(proto.graph):
        if node.domain in ("", "ai.onnx") and not onnx.defs.has(node.op_type, "") and node.op_type in ort_default_ops:
            node.domain = "qvla.checker.ort_default_domain"
        if node.domain not in imports and node.domain not in ("", "ai.onnx"):
            proto.opset_import.add(domain=node.domain, version=1)
            imports.add(node.domain)
    return proto


def _drop_shapeless(graph: onnx.GraphProto) -> None:
    """Outputs and value_info of tensor type but unknown rank: the checker wants a shape there, ONNX
    Runtime does not (an output of an op onnx cannot infer, such as a com.microsoft one)."""
    def shapeless(v: onnx.ValueInfoProto) -> bool:
        return v.type.HasField("tensor_type") and not v.type.tensor_type.HasField("shape")

    for field in (graph.output, graph.value_info):
        keep = [v for v in field if not shapeless(v)]
        del field[:]
        field.extend(keep)


def _keep_for_check(tensor: ir.TensorProtocol) -> bool:
    return tensor.nbytes <= _INLINE_FOR_CHECK or tensor.dtype.is_integer() and tensor.nbytes <= 16 * _INLINE_FOR_CHECK


def _proto_nodes(graph: onnx.GraphProto):
    for node in graph.node:
        yield node
        for attr in node.attribute:
            for sub in [attr.g] if attr.type == onnx.AttributeProto.GRAPH else list(attr.graphs):
                yield from _proto_nodes(sub)


def check_ops_known_to_ort(path: Path, model: ir.Model) -> None:
    """Every node's op is one ONNX Runtime's CPU provider has (or a function the model defines):
    the compile runs the model in ORT to calibrate it, and a deployment would too."""
    known = _ort_ops()
    if known is None:  # a build without schemas: check nothing rather than refuse a good model
        return
    local = {(f.domain, f.name) for f in model.functions.values()}
    for graph in model.graphs():
        for node in graph:
            domain = "" if node.domain == "ai.onnx" else node.domain
            if (domain, node.op_type) not in known and (node.domain, node.op_type) not in local:
                raise QvlaInputError(f"{path}: node {node.name or node.op_type!r} is op {node.op_type!r} of domain "
                                     f"{domain or 'ai.onnx'!r}, which ONNX Runtime's CPU provider does not have (qvla "
                                     "runs the model in it to calibrate); export the model without it")


@functools.cache
def _ort_ops() -> frozenset[tuple[str, str]] | None:
    """(domain, op type) of every op ONNX Runtime registers a schema for ('' = the ONNX domain)."""
    if get_all_operator_schema is None:
        return None
    try:
        return frozenset(("" if s.domain == "ai.onnx" else s.domain, s.name) for s in get_all_operator_schema())
    except Exception:
        return None


def _ort_default_domain_ops() -> set[str]:
    """Ops ONNX Runtime registers in the default domain."""
    ops = _ort_ops()
    if ops is None:  # a build without schemas: the one ORT's transformer optimizer emits
        return {"SimplifiedLayerNormalization"}
    return {name for domain, name in ops if domain == ""}


def check_external_lengths(path: Path, model: ir.Model) -> None:
    for tensor, _ in constant_tensors(model):
        if not isinstance(tensor, ir.ExternalTensor):
            continue
        need = tensor.nbytes
        if tensor.length is not None and tensor.length != need:
            raise QvlaInputError(f"{path}: external tensor {tensor.name!r} declares {tensor.length} bytes, its dtype "
                                 f"and shape {list(tensor.shape)} need {need}")
        size = os.path.getsize(tensor.path)
        end = (tensor.offset or 0) + need
        if end > size:
            raise QvlaInputError(f"{path}: external tensor {tensor.name!r} needs bytes {tensor.offset or 0}-{end} of "
                                 f"{os.path.basename(tensor.path)}, which has only {size}: the data file is truncated")


def check_finite(model: ir.Model) -> None:
    for tensor, readers in constant_tensors(model):
        if not tensor.dtype.is_floating_point() or tensor.size == 0:
            continue
        array = tensor.numpy()
        try:
            if array.dtype.kind != "f":  # ml_dtypes (bfloat16, float8, ...): check in float32, one tensor at a time
                array = array.astype(np.float32)
            if np.isnan(array).any():
                raise QvlaInputError(f"constant {tensor.name!r} contains NaN: the model's weights are broken")
            if np.isinf(array).any() and _is_weight(readers):
                raise QvlaInputError(f"weight {tensor.name!r} contains Inf: the model's weights are broken")
        finally:
            del array
            if isinstance(tensor, ir.ExternalTensor):
                tensor.release()  # drop the mmap: the compile reads the weights again when it needs them


def _clip(text: str, limit: int = 400) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."
