"""The calibration buffer: recorded model inputs, validated against the model's signature.

Format: an `.npz` whose keys are the model's input names; axis 0 of every array concatenates the
samples along the model's batch axis, so sample i is `arr[i:i+1]` for every key. A folder of such
files is read as their concatenation, in sorted file-name order.

Reading is bounded (core.bounded_npz): only regular files are opened (a folder's `*.npz`, hidden
ones skipped, symlinks resolved and kept inside the folder); every member's sizes and header are
checked against the model's signature and a byte limit (default: LIMIT_FACTOR x SAMPLE_CAP samples
of the model's inputs, at least MIN_MAX_BYTES) before any data is read; each array is then
allocated once and filled member by member. Checks on values (NaN/Inf, index ranges) follow.

A graph exported with a fixed batch (axis 0 a number, e.g. 1, on its inputs) only accepts feeds of
exactly that many samples: the buffer then runs at that batch size whatever size is asked for.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.bounded_npz import TRUST_HINT, ArraySpec, Member, file_kind, open_npz, read_members, size_text
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.io_contract import check_buffer_fits, check_buffer_parts

# The default limit on a buffer's arrays: LIMIT_FACTOR x SAMPLE_CAP samples of the model's inputs.
SAMPLE_CAP = 1024  # the samples a buffer is sized for (qvla-calib records 128 by default)
LIMIT_FACTOR = 4
SYMBOLIC_DIM = 1024  # what a symbolic non-batch dimension (a token count) counts as
MIN_MAX_BYTES = 256 * 2**20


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


def load_calibration_buffer(path: str | os.PathLike, model: ir.Model,
                            max_bytes: int | None = None) -> CalibrationBuffer:
    """The buffer at `path` (an .npz or a folder of them) for `model`, every check (module
    docstring) done on the headers before any data is read, except those on values. `max_bytes`:
    the most its arrays may hold (default `default_max_bytes(model)`); a buffer given an explicit
    limit is trusted up to it (no compression-ratio check)."""
    path = Path(path)
    files = buffer_files(path)
    parts = [read_members(f, trusted=max_bytes is not None) for f in files]
    specs = _declared(files, parts, model, path)
    _check_size(specs, path, default_max_bytes(model) if max_bytes is None else max_bytes, default=max_bytes is None)
    arrays = _read_arrays(files, parts, specs)
    _check_finite(arrays)
    check_buffer_fits(arrays, model, path)  # shared symbolic dims, Gather index ranges
    fixed = fixed_batch(model)
    samples = next(iter(arrays.values())).shape[0]
    if fixed is not None and samples % fixed:
        raise QvlaInputError(f"calibration buffer {path} has {samples} samples; the model's batch axis is fixed at "
                             f"{fixed}, so it needs a multiple of {fixed}")
    return CalibrationBuffer(arrays, fixed)


def _declared(files: list[Path], parts: list[dict[str, Member]], model: ir.Model, where: Path) -> dict[str, ArraySpec]:
    """The concatenated arrays as the headers declare them, checked against each other and the
    model's signature."""
    keys = set(parts[0])
    for f, p in zip(files, parts):
        if set(p) != keys:
            raise QvlaInputError(f"calibration file {f} has keys {sorted(p)}, expected {sorted(keys)}")
    check_buffer_parts(files, parts)  # 0-d arrays, files that disagree
    return _validate({k: ArraySpec((sum(p[k].shape[0] for p in parts), *parts[0][k].shape[1:]), parts[0][k].dtype)
                      for k in sorted(keys)}, model, where)


def buffer_files(path: Path) -> list[Path]:
    """The files a buffer reads (module docstring): `path`, or the `*.npz` of a folder."""
    if not path.is_dir():
        try:
            kind = file_kind(os.stat(path).st_mode)
        except FileNotFoundError:
            raise QvlaInputError(f"calibration buffer not found: {path}") from None
        except OSError as exc:
            raise QvlaInputError(f"calibration buffer {path} cannot be read: {exc.strerror}") from exc
        if kind is not None:
            raise QvlaInputError(f"calibration buffer {path} is {kind}, not a regular file; refusing to read it")
        return [path]
    root = path.resolve()
    files = [_folder_file(f, root) for f in sorted(path.glob("*.npz")) if not f.name.startswith(".")]
    if not files:
        raise QvlaInputError(f"calibration folder {path} holds no .npz files")
    return files


def _folder_file(entry: Path, root: Path) -> Path:
    """A folder's file, symlinks resolved: a regular file inside the folder (as external data
    must stay inside the model's folder), else refused."""
    try:
        target = entry.resolve(strict=True)
        kind = file_kind(os.stat(target).st_mode)
    except (OSError, RuntimeError) as exc:  # a broken symlink, a symlink loop
        reason = getattr(exc, "strerror", None) or exc
        raise QvlaInputError(f"calibration file {entry} cannot be read: {reason}") from exc
    if not target.is_relative_to(root):
        raise QvlaInputError(f"calibration file {entry} is a symlink to {target}, outside the calibration folder; "
                             "refusing to read it")
    if kind is not None:
        raise QvlaInputError(f"calibration file {entry} is {kind}, not a regular file; refusing to read it")
    return target


def default_max_bytes(model: ir.Model) -> int:
    """LIMIT_FACTOR x SAMPLE_CAP samples of the model's inputs (a symbolic non-batch dimension
    counted as SYMBOLIC_DIM), at least MIN_MAX_BYTES."""
    per_sample = 0
    for value in model.graph.inputs:
        if value.name in model.graph.initializers or value.dtype is None:
            continue
        dims = list(value.shape)[1:] if value.shape is not None else [SYMBOLIC_DIM]
        per_sample += value.dtype.itemsize * math.prod(d if isinstance(d, int) else SYMBOLIC_DIM for d in dims)
    return max(MIN_MAX_BYTES, math.ceil(LIMIT_FACTOR * SAMPLE_CAP * per_sample))


def _check_size(specs: dict[str, ArraySpec], where: Path, limit: int, *, default: bool) -> None:
    total = sum(s.nbytes for s in specs.values())
    if total > limit:
        biggest = max(specs, key=lambda k: specs[k].nbytes)
        why = (f"the default limit for this model ({LIMIT_FACTOR} x {SAMPLE_CAP} samples of its inputs)"
               if default else "the limit given")
        raise QvlaInputError(f"calibration buffer {where} would hold {size_text(total)} of arrays (the largest "
                             f"{biggest!r}, shape {list(specs[biggest].shape)} of {specs[biggest].dtype}), more than "
                             f"{size_text(limit)}, {why}{'; ' + TRUST_HINT + ' raises it' if default else ''}")


def _read_arrays(files: list[Path], parts: list[dict[str, Member]],
                 specs: dict[str, ArraySpec]) -> dict[str, np.ndarray]:
    """The concatenated arrays, each allocated once and filled member by member."""
    arrays = {k: np.empty(s.shape, s.dtype) for k, s in specs.items()}
    starts = dict.fromkeys(specs, 0)
    for f, part in zip(files, parts):
        with open_npz(f) as zf:
            for key, member in part.items():
                n = member.shape[0]
                member.read_into(arrays[key][starts[key]: starts[key] + n], zf)
                starts[key] += n
    return arrays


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


def _validate(arrays: dict[str, ArraySpec], model: ir.Model, where: Path) -> dict[str, ArraySpec]:
    """The signature checks on the declared arrays; returns them with the dtypes to read them as."""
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
            arr = arrays[value.name] = ArraySpec(arr.shape, expected)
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
    return arrays


def _check_finite(arrays: dict[str, np.ndarray]) -> None:
    """No NaN/Inf in a float input (checked 1 MiB of mask at a time, not a mask of the whole array)."""
    for name, arr in arrays.items():
        if not np.issubdtype(arr.dtype, np.floating):
            continue
        rows = max(1, 2**20 // max(1, math.prod(arr.shape[1:])))
        if not all(np.isfinite(arr[i: i + rows]).all() for i in range(0, arr.shape[0], rows)):
            raise QvlaInputError(f"calibration input {name!r} contains NaN or Inf")
