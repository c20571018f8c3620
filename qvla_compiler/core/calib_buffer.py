"""The calibration buffer: recorded model inputs, validated against the model's signature.

Format: an `.npz` whose keys are the model's input names; axis 0 of every array concatenates the
samples along the model's batch axis, so sample i is `arr[i:i+1]` for every key. A folder of such
files is read as their concatenation, in sorted file-name order.

A graph exported with a fixed batch (axis 0 a number, e.g. 1, on its inputs) only accepts feeds of
exactly that many samples: the buffer then runs at that batch size whatever size is asked for.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.io_contract import check_buffer_fits, check_buffer_parts


class CalibrationBuffer:
    """Validated calibration samples; `batches(n)` yields ORT feed dicts of up to n samples
    (exactly `fixed_batch` samples when the model's batch axis is fixed)."""

    def __init__(self, arrays: dict[str, np.ndarray], fixed_batch: int | None = None):
        self.arrays = arrays
        self.num_samples = next(iter(arrays.values())).shape[0] if arrays else 0
        self.fixed_batch = fixed_batch

    def batches(self, batch_size: int) -> Iterator[dict[str, np.ndarray]]:
        batch_size = self.fixed_batch or batch_size
        for start in range(0, self.num_samples, batch_size):
            yield {k: v[start : start + batch_size] for k, v in self.arrays.items()}


def load_calibration_buffer(path: str | os.PathLike, model: ir.Model) -> CalibrationBuffer:
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.npz"))
        if not files:
            raise QvlaInputError(f"calibration folder {path} holds no .npz files")
    elif path.is_file():
        files = [path]
    else:
        raise QvlaInputError(f"calibration buffer not found: {path}")
    parts = [_read_npz(f) for f in files]
    keys = set(parts[0])
    for f, p in zip(files, parts):
        if set(p) != keys:
            raise QvlaInputError(f"calibration file {f} has keys {sorted(p)}, expected {sorted(keys)}")
    check_buffer_parts(files, parts)  # before np.concatenate, which fails on 0-d or disagreeing arrays
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in sorted(keys)}
    _validate(arrays, model, path)
    check_buffer_fits(arrays, model, path)  # shared symbolic dims, Gather index ranges
    fixed = fixed_batch(model)
    samples = next(iter(arrays.values())).shape[0]
    if fixed is not None and samples % fixed:
        raise QvlaInputError(f"calibration buffer {path} has {samples} samples; the model's batch axis is fixed at "
                             f"{fixed}, so it needs a multiple of {fixed}")
    return CalibrationBuffer(arrays, fixed)


def fixed_batch(model: ir.Model) -> int | None:
    """The batch size the model's inputs fix on axis 0 (None when no input fixes it)."""
    sizes = {}
    for value in model.graph.inputs:
        if value.name not in model.graph.initializers and value.shape is not None and len(value.shape) > 0:
            if isinstance(value.shape[0], int):
                sizes[value.name] = value.shape[0]
    if len(set(sizes.values())) > 1:
        raise QvlaInputError(f"model inputs fix different sizes on axis 0 {sizes}: the calibration buffer's axis 0 "
                             "must be the batch axis of every input")
    return next(iter(sizes.values()), None)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:
        raise QvlaInputError(f"calibration buffer {path} is not a readable .npz ({type(exc).__name__})") from exc


def _validate(arrays: dict[str, np.ndarray], model: ir.Model, where: Path) -> None:
    inputs = [v for v in model.graph.inputs if v.name not in model.graph.initializers]
    names = {v.name for v in inputs}
    missing = [v.name for v in inputs if v.name not in arrays]
    if missing:
        raise QvlaInputError(f"calibration buffer {where} is missing model input(s): {', '.join(missing)}")
    extra = sorted(set(arrays) - names)
    if extra:
        raise QvlaInputError(f"calibration buffer {where} has key(s) that are not model inputs: {', '.join(extra)}")
    counts = {k: a.shape[0] if a.ndim else -1 for k, a in arrays.items()}
    if min(counts.values()) <= 0:
        raise QvlaInputError(f"calibration buffer {where} is empty")
    if len(set(counts.values())) != 1:
        raise QvlaInputError(f"calibration buffer {where}: inputs disagree on the number of samples {counts}")
    for value in inputs:
        arr = arrays[value.name]
        expected = value.dtype.numpy() if value.dtype is not None else arr.dtype
        if arr.dtype == np.dtype("V2") and expected.itemsize == 2 and expected.kind == "V":
            # np.savez writes a bfloat16 array as 2-byte records: read them back as what they are
            arr = arrays[value.name] = arr.view(expected)
        if arr.dtype != expected:
            raise QvlaInputError(f"calibration input {value.name!r} has dtype {arr.dtype}, the model expects {expected}")
        if value.shape is not None and arr.ndim != len(value.shape):
            raise QvlaInputError(
                f"calibration input {value.name!r} has rank {arr.ndim}, the model expects rank {len(value.shape)}"
            )
        if value.shape is not None:
            for axis, (dim, size) in enumerate(zip(value.shape, arr.shape)):
                if axis > 0 and isinstance(dim, int) and dim != size:
                    raise QvlaInputError(
                        f"calibration input {value.name!r} has size {size} on axis {axis}, the model expects {dim}"
                    )
        if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
            raise QvlaInputError(f"calibration input {value.name!r} contains NaN or Inf")
