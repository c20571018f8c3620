"""Loading and saving ONNX models safely.

Loading validates what a compiler needs before touching the graph: the file is ONNX, its default
opset is one we support, and external data stays inside the model's folder (a tensor whose
`location` climbs out with `..` or is absolute would make us read an arbitrary file).
Saving never leaves a partial file: everything is written into a temporary folder beside the
destination (named after the process, core.leftovers) and renamed into place only once complete,
a model and its external data so that the old pair or the new one is whole at any instant
(core.model_replace).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import onnx
import onnx_ir as ir

from qvla_compiler.core import leftovers
from qvla_compiler.core.atomic import umask
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.model_replace import replace_model

# 17..23. Below 21, INT4 needs a conversion to 21 (passes/convert_opset.py); 22 and 23 are kept as
# they are (23 brings the Attention and RMSNormalization ops, which ONNX Runtime 1.32 runs).
SUPPORTED_OPSETS = range(17, 24)
_EXTERNAL_DATA_THRESHOLD = 2**31 - 2**26  # leave protobuf headroom below its 2 GiB limit


def load_model(path: str | os.PathLike) -> ir.Model:
    path = Path(path)
    if not path.is_file():
        raise QvlaInputError(f"model file not found: {path}")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError, RuntimeError, ... for garbage input
        raise QvlaInputError(f"{path} is not a readable ONNX model ({type(exc).__name__})") from exc
    if not proto.graph.node:
        raise QvlaInputError(f"{path} is not a readable ONNX model (its graph has no nodes)")
    opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), None)
    if opset not in SUPPORTED_OPSETS:
        raise QvlaInputError(
            f"{path} uses opset {opset}; qvla supports opsets "
            f"{SUPPORTED_OPSETS.start}-{SUPPORTED_OPSETS.stop - 1}"
        )
    _check_external_data(proto, path.parent)
    try:  # what ir.load does, on the proto already parsed (a big inline model is parsed once, not twice)
        model = ir.serde.deserialize_model(proto)
        ir.external_data.set_base_dir(model.graph, str(path.parent))
        return model
    except Exception as exc:
        raise QvlaInputError(f"{path} could not be loaded: {exc}") from exc


def _check_external_data(proto: onnx.ModelProto, folder: Path) -> None:
    root = folder.resolve()
    for tensor in proto_tensors(proto.graph):
        if tensor.data_location != onnx.TensorProto.EXTERNAL:
            continue
        location = next((e.value for e in tensor.external_data if e.key == "location"), "")
        target = (root / location).resolve()
        if os.path.isabs(location) or not target.is_relative_to(root):
            raise QvlaInputError(
                f"external data of tensor {tensor.name!r} points outside the model's folder "
                f"({location!r}); refusing to read it"
            )
        if not target.is_file():
            raise QvlaInputError(f"external data file {location!r} of tensor {tensor.name!r} is missing")


def proto_tensors(graph: onnx.GraphProto):
    yield from graph.initializer
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.TENSOR:
                yield attr.t
            for sub in [attr.g] if attr.type == onnx.AttributeProto.GRAPH else list(attr.graphs):
                yield from proto_tensors(sub)


def model_bytes(model: ir.Model) -> int:
    """Bytes of all initializers (the weights), as stored."""
    return sum(v.const_value.nbytes for v in model.graph.initializers.values() if v.const_value is not None)


def has_external_data(model: ir.Model) -> bool:
    """Some weight of `model` (an initializer or a Constant node's value) is still read from an
    external data file (as loaded)."""
    if any(isinstance(v.const_value, ir.ExternalTensor) for v in model.graph.initializers.values()):
        return True
    return any(isinstance(a.value, ir.ExternalTensor) for node in ir.traversal.RecursiveGraphIterator(model.graph)
               if node.op_type == "Constant" for a in node.attributes.values() if a.type == ir.AttributeType.TENSOR)


def save_model(model: ir.Model, path: str | os.PathLike, external_data: bool | None = None) -> None:
    """Atomically write `model` to `path`: self-contained, or with its weights in `<name>.data` beside
    it when `external_data` is True or the weights exceed ~2 GB (protobuf's limit). Tensors still
    read from the input's external data are copied, never referred to.

    External data is also what keeps a big model's session small: ONNX Runtime parses an inline
    model's whole protobuf into memory before it builds its own copy of the weights."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    external = bool(external_data) or model_bytes(model) >= _EXTERNAL_DATA_THRESHOLD
    if not external:  # an external save copies each tensor's bytes into the new data file itself
        ir.external_data.load_to_model(model)
    data = path.with_name(path.name + ".data") if external else None
    staging = Path(leftovers.mkdtemp(".qvla-", dir=path.parent))
    try:
        try:
            ir.save(model, staging / path.name, external_data=data.name if external else None)
        except OSError as exc:  # a write refused (disk full, file size limit): name the output, not the staging file
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        for f in staging.iterdir():  # mkdtemp's 0700 folder must not make the outputs private
            os.chmod(f, 0o666 & ~umask())
        replace_model(staging, path, data)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
