"""The dynamo export of a policy graph, and what the exported file says about itself."""

from __future__ import annotations

import contextlib
import io
import time
import warnings
from pathlib import Path

import numpy as np


def export_onnx(module, inputs: dict[str, np.ndarray], path: Path, output_name: str = "actions",
                dynamic_batch: bool = True, optimize: bool = True) -> dict:
    """Dynamo export with named inputs and a dynamic batch axis; weights go to external data
    (`<name>.data` beside the model) when the model is over 2 GB. Written to a temporary name first."""
    import torch

    args = tuple(torch.from_numpy(v) for v in inputs.values())
    names = list(inputs)
    dynamic = None
    if dynamic_batch:
        batch = torch.export.Dim("batch", min=1, max=1024)
        dynamic = (tuple({0: batch} for _ in names),)  # the wrappers take *args
    size = sum(p.numel() * p.element_size() for p in module.parameters())
    external = size > 1.8 * 2**30
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.onnx")
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(module, args, dynamo=True, input_names=names, output_names=[output_name],
                                    dynamic_shapes=dynamic, optimize=optimize, verbose=False)
        program.save(str(tmp), external_data=external)
    seconds = time.perf_counter() - start
    data_tmp = tmp.with_name(tmp.name + ".data")
    if data_tmp.exists():
        _rewrite_external_location(tmp, data_tmp.name, path.name + ".data")
        data_tmp.replace(path.with_name(path.name + ".data"))
    tmp.replace(path)
    return {"export_seconds": round(seconds, 1), "external_data": external, "dynamic_batch": _has_dynamic_batch(path)}


def _has_dynamic_batch(path: Path) -> bool:
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    return all(bool(v.type.tensor_type.shape.dim[0].dim_param) for v in graph.input if v.type.tensor_type.shape.dim)


def _rewrite_external_location(model_path: Path, old: str, new: str) -> None:
    import onnx

    model = onnx.load(str(model_path), load_external_data=False)
    for tensor in model.graph.initializer:
        for entry in tensor.external_data:
            if entry.key == "location" and entry.value == old:
                entry.value = new
    onnx.save(model, str(model_path))

