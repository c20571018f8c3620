"""The dynamo export of an nn.Module with named inputs and outputs (the LeRobot graphs, bench/real_graphs)."""

from __future__ import annotations

import contextlib
import io
import logging
import time
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import torch

# torch.onnx's op registry logs a WARNING for each torchvision op it skips when torchvision is not
# installed (4 lines an export): nothing a qvla export uses. `quiet_registry` drops those records,
# for the duration of an export only.
_REGISTRY_LOGGER = "torch.onnx._internal.exporter._registration"


def _not_torchvision_skip(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("torchvision is not installed")


@contextlib.contextmanager
def quiet_registry():
    """Inside the block, torch.onnx's "torchvision is not installed. Skipping torchvision::..." lines
    are not logged; every other record of that logger is."""
    logger = logging.getLogger(_REGISTRY_LOGGER)
    logger.addFilter(_not_torchvision_skip)
    try:
        yield
    finally:
        logger.removeFilter(_not_torchvision_skip)


# The dynamo exporter records each node's Python stack (file paths and line numbers of the code
# that traced it): the bytes would change with every edit of the model code and every checkout
# path while the graph stays the same. The name scopes (module paths), which qvla reads, stay.
_STACK_TRACE = "pkg.torch.onnx.stack_trace"


def drop_stack_traces(model) -> None:
    for node in ir.traversal.RecursiveGraphIterator(model.graph):
        node.metadata_props.pop(_STACK_TRACE, None)


def export_onnx(module, inputs: dict[str, np.ndarray], path: Path, output_name: str | list[str] = "actions",
                dynamic_batch: bool = True, optimize: bool = True) -> dict:
    """Dynamo export with named inputs (``inputs``' keys, in order: the module takes them as *args)
    and outputs, a dynamic batch axis (axis 0 of every input) unless ``dynamic_batch`` is False;
    weights go to external data (`<name>.data` beside the model) when the model is over 2 GB.
    Written to a temporary name first. The nodes' recorded Python stack traces are dropped (they
    change with every checkout path; the name scopes stay)."""
    path = Path(path)
    args = tuple(torch.from_numpy(v) for v in inputs.values())
    names = list(inputs)
    outputs = [output_name] if isinstance(output_name, str) else list(output_name)
    dynamic = None
    if dynamic_batch:
        batch = torch.export.Dim("batch", min=1, max=1024)
        dynamic = (tuple({0: batch} for _ in names),)  # the wrappers take *args
    size = sum(p.numel() * p.element_size() for p in module.parameters())
    external = size > 1.8 * 2**30
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.onnx")
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings(), torch.no_grad(), quiet_registry():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(module, args, dynamo=True, input_names=names, output_names=outputs,
                                    dynamic_shapes=dynamic, optimize=optimize, verbose=False)
        drop_stack_traces(program.model)
        program.save(str(tmp), external_data=external)
    seconds = time.perf_counter() - start
    data_tmp = tmp.with_name(tmp.name + ".data")
    if data_tmp.exists():
        _rewrite_external_location(tmp, data_tmp.name, path.name + ".data")
        data_tmp.replace(path.with_name(path.name + ".data"))
    tmp.replace(path)
    return {"export_seconds": round(seconds, 1), "external_data": external, "dynamic_batch": _has_dynamic_batch(path)}


def export_batch_or_one(module, make_inputs, path: Path, output_name: str | list[str] = "actions",
                        try_dynamic: bool = True) -> dict:
    """Export at a dynamic batch (example inputs of batch 2); where torch.export specializes the batch
    (model code looping over it in Python), export what a deployment at batch 1 has. ``make_inputs(batch)``;
    ``try_dynamic`` False: a graph known to specialize, exported at batch 1 straight away."""
    info = export_onnx(module, make_inputs(2), path, output_name) if try_dynamic else {"dynamic_batch": False}
    if not info["dynamic_batch"]:
        info = export_onnx(module, make_inputs(1), path, output_name, dynamic_batch=False)
        info["batch_specialized"] = "torch.export specialized the batch axis; exported at batch 1"
    return info


def _has_dynamic_batch(path: Path) -> bool:
    graph = onnx.load(str(path), load_external_data=False).graph
    return all(bool(v.type.tensor_type.shape.dim[0].dim_param) for v in graph.input if v.type.tensor_type.shape.dim)


def _rewrite_external_location(model_path: Path, old: str, new: str) -> None:
    model = onnx.load(str(model_path), load_external_data=False)
    for tensor in model.graph.initializer:
        for entry in tensor.external_data:
            if entry.key == "location" and entry.value == old:
                entry.value = new
    onnx.save(model, str(model_path))
