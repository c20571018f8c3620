"""The I/O contract of the qvla commands: what they refuse before doing any work.

Outputs (`check_output_paths`). A command writes only to paths that are none of its inputs (the
model, any external-data file the model reads, the calibration buffer or any file of a buffer
folder, a reference model, a checkpoint) and none of its other outputs, in a folder that is a
writable directory (missing folders are created when the command allows it; the nearest existing
one must then be a writable directory, so an output can never lie under a regular file), never
onto an existing directory or a non-regular file, never under a virtual file system (/proc, /sys).
Paths are compared after resolving symlinks, and existing files by identity (hard links).

Models (`validate_model`, its checks in model_checks.py): an IR version this onnx knows, external
data files that hold every byte their tensors declare, the onnx checker with full (strict) shape
inference, no NaN in any float constant nor Inf in a linear's or a norm's weight (an Inf elsewhere
is a legitimate mask or clamp bound), and only ops ONNX Runtime's CPU provider has.

Calibration buffers: `check_buffer_parts` runs on the files of a buffer before they are
concatenated (no 0-d arrays; every file agrees with the first on dtype, rank and every non-batch
axis); `check_buffer_fits` on the concatenated arrays (inputs sharing a symbolic dimension name
give it one size; integer inputs that index a constant table through Gather stay inside it).

Every refusal is a QvlaInputError: one line, exit status 2.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.model_checks import (check_external_lengths, check_finite, check_onnx, check_ops_known_to_ort,
                                             constant_tensors)
from qvla_compiler.core.model_io import proto_tensors

VIRTUAL_FILE_SYSTEMS = ("/proc", "/sys")
MIN_IR_VERSION = 3  # the first IR version with opset imports
PLOT_FILES = ("atm_alpha.png", "ohb_beta.png", "logit_std.png")  # what qvla_compiler.plots.write_plots writes

# ---------------------------------------------------------------------------------------------
# output paths


def _resolved(path: str | os.PathLike) -> Path:
    return Path(os.path.abspath(os.path.expanduser(os.fspath(path)))).resolve()


def _same_file(a: Path, b: Path) -> bool:
    if a == b:
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _files_of(path: str | os.PathLike) -> list[Path]:
    """`path` itself, or every file directly inside it when it is a folder (a buffer folder)."""
    p = _resolved(path)
    if p.is_dir():
        return [p] + sorted(f for f in p.iterdir() if f.is_file())
    return [p]


def protected_inputs(model: str | os.PathLike | None = None, model_ir: ir.Model | None = None,
                     calib: str | os.PathLike | None = None,
                     others: Iterable[tuple[str, str | os.PathLike | None]] = ()) -> list[tuple[str, Path]]:
    """(description, path) of every file a command reads and so must never write: the model, the
    external-data files of `model_ir`, the calibration buffer (and every file of a buffer folder)
    and `others` ((description, path) pairs; a None path is skipped)."""
    out: list[tuple[str, Path]] = []
    if model:
        out.append(("the input model", _resolved(model)))
    if model_ir is not None:
        out += [(f"an external-data file of the input model ({p.name})", p) for p in external_data_files(model_ir)]
    if calib:
        files = _files_of(calib)
        out.append(("the calibration buffer", files[0]))
        out += [(f"a file of the calibration buffer folder ({f.name})", f) for f in files[1:]]
    out += [(desc, _resolved(path)) for desc, path in others if path]
    return out


def model_files(path: str | os.PathLike | None, desc: str = "the input model") -> list[tuple[str, Path]]:
    """(description, path) of an ONNX model file and the external-data files it names, for commands
    that hand the model to ONNX Runtime without loading it here (qvla-eval, qvla-calib). Never
    raises: an unreadable model is reported by whoever loads it."""
    if not path:
        return []
    out = [(desc, _resolved(path))]
    try:
        proto = onnx.load(os.fspath(path), load_external_data=False)
    except Exception:
        return out
    folder = _resolved(path).parent
    for tensor in proto_tensors(proto.graph):
        if tensor.data_location == onnx.TensorProto.EXTERNAL:
            location = next((e.value for e in tensor.external_data if e.key == "location"), "")
            if location:
                out.append((f"an external-data file of {desc} ({location})", _resolved(folder / location)))
    unique = {}
    for desc_, file in out:
        unique.setdefault(file, desc_)
    return [(d, f) for f, d in unique.items()]


def check_output_paths(outputs: Mapping[str, str | os.PathLike | None], inputs: Sequence[tuple[str, Path]], *,
                       folders: Mapping[str, tuple[str | os.PathLike | None, Iterable[str]]] | None = None,
                       companions: Mapping[str, Iterable[str | os.PathLike]] | None = None,
                       create_folders: bool = True) -> None:
    """Refuse an output path that would destroy an input, collide with another output, or cannot be
    written (module docstring), before any work is done.

    outputs: option -> file path (None: not given). folders: option -> (folder path, names of the
    files written inside it), for outputs that are folders (--plot). companions: option -> other
    files writing that output may create (a model's `<name>.data`). inputs: `protected_inputs(...)`.
    create_folders: a missing output folder is created (else it must exist).
    """
    folders = dict(folders or {})
    companions = dict(companions or {})
    written: list[tuple[str, Path]] = []  # (option, file) of everything the outputs may write
    for flag, path in outputs.items():
        if path is None or path == "":
            continue
        target = _check_location(flag, path, is_folder=False, create_folders=create_folders)
        written.append((flag, target))
        for companion in companions.get(flag, ()):
            written.append((flag, _check_location(f"{flag} (its companion {os.path.basename(os.fspath(companion))})",
                                                  companion, is_folder=False, create_folders=create_folders)))
    for flag, (path, names) in folders.items():
        if path is None or path == "":
            continue
        target = _check_location(flag, path, is_folder=True, create_folders=create_folders)
        written.append((flag, target))
        written += [(flag, target / n) for n in names]
    for flag, target in written:
        for desc, source in inputs:
            if _same_file(target, source):
                what = "the input" if desc == "the input model" else "it"
                raise QvlaInputError(f"{flag} {target} is {desc}; refusing to overwrite {what}")
    for i, (flag, target) in enumerate(written):
        for other_flag, other in written[i + 1:]:
            if other_flag != flag and _same_file(target, other):
                raise QvlaInputError(f"{flag} and {other_flag} would both write {target}; each output needs its own path")


# Room a staging name needs beside an output's own (`.NAME.qvla-<pid>-<host>-<random>`, core.leftovers).
_STAGING_NAME_ROOM = 48


def _check_location(flag: str, path: str | os.PathLike, *, is_folder: bool, create_folders: bool) -> Path:
    raw = os.fspath(path)
    if "\0" in raw:
        raise QvlaInputError(f"{flag} {raw!r}: a path cannot hold a NUL byte")
    try:
        target = _resolved(raw)
    except (RuntimeError, OSError) as exc:  # pathlib: "Symlink loop from ..." (RuntimeError on 3.11)
        raise QvlaInputError(f"{flag} {raw}: {exc.strerror if isinstance(exc, OSError) else 'a symlink loop'}") from None
    _check_name_length(flag, raw, target)
    for root in VIRTUAL_FILE_SYSTEMS:
        if target == Path(root) or Path(root) in target.parents:
            raise QvlaInputError(f"{flag} {raw} is under {root}, a virtual file system; write to a real folder")
    if is_folder:
        if target.exists() and not target.is_dir():
            raise QvlaInputError(f"{flag} {raw} exists and is not a directory")
        if target.is_dir():
            if not os.access(target, os.W_OK | os.X_OK):
                raise QvlaInputError(f"{flag} {raw}: the folder is not writable")
            return target
    else:
        if target.is_dir():
            raise QvlaInputError(f"{flag} {raw} is an existing directory; give a file path")
        if target.exists() and not target.is_file():
            raise QvlaInputError(f"{flag} {raw} exists and is not a regular file")
    parent = target.parent
    if not create_folders and not parent.is_dir():
        if parent.exists():
            raise QvlaInputError(f"{flag} {raw}: {parent} is not a directory")
        raise QvlaInputError(f"{flag} {raw}: output folder does not exist: {parent}")
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise QvlaInputError(f"{flag} {raw} lies under {existing}, which is a file, not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise QvlaInputError(f"{flag} {raw}: output folder {existing} is not writable")
    return target


def _check_name_length(flag: str, raw: str, target: Path) -> None:
    """The file system's NAME_MAX / PATH_MAX, with room for the staging names written beside it."""
    existing = target.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        name_max, path_max = os.pathconf(existing, "PC_NAME_MAX"), os.pathconf(existing, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    longest = max(len(os.fsencode(part)) for part in target.parts)
    if longest + _STAGING_NAME_ROOM > name_max:
        raise QvlaInputError(f"{flag} {raw[:60]}...: a name of {longest} bytes; this file system allows {name_max}, "
                             f"{name_max - _STAGING_NAME_ROOM} with the staging names written beside it")
    if len(os.fsencode(str(target))) + _STAGING_NAME_ROOM > path_max:
        raise QvlaInputError(f"{flag} {raw[:60]}...: the path is longer than this file system allows ({path_max})")


# ---------------------------------------------------------------------------------------------
# models (the checks themselves: model_checks.py)


def external_data_files(model: ir.Model) -> list[Path]:
    files = {}
    for tensor, _ in constant_tensors(model):
        if isinstance(tensor, ir.ExternalTensor):
            path = _resolved(tensor.path)
            files[path] = None
    return list(files)


def validate_model(path: str | os.PathLike, model: ir.Model) -> None:
    """Refuse a model qvla cannot compile correctly (module docstring); `model` is
    `model_io.load_model(path)`."""
    path = Path(path)
    version = model.ir_version
    if not MIN_IR_VERSION <= (version or 0) <= onnx.IR_VERSION:
        raise QvlaInputError(f"{path} has IR version {version}; qvla reads IR versions {MIN_IR_VERSION}-{onnx.IR_VERSION} "
                             f"(onnx {onnx.__version__})")
    check_external_lengths(path, model)
    check_onnx(path, model)
    check_finite(model)
    check_ops_known_to_ort(path, model)


# ---------------------------------------------------------------------------------------------
# calibration buffers


def check_buffer_parts(files: Sequence[Path], parts: Sequence[Mapping[str, np.ndarray]]) -> None:
    """Before concatenating a buffer's files: no 0-d arrays, and every file agrees with the first
    on each key's dtype, rank and non-batch axes."""
    first_file, first = files[0], parts[0]
    for f, part in zip(files, parts):
        for key, arr in part.items():
            if arr.ndim == 0:
                raise QvlaInputError(f"calibration input {key!r} in {f} is a 0-d array; axis 0 of every array must "
                                     "count the samples")
            ref = first[key]
            if arr.dtype != ref.dtype:
                raise QvlaInputError(f"calibration input {key!r} has dtype {arr.dtype} in {f} but {ref.dtype} in "
                                     f"{first_file}")
            if arr.ndim != ref.ndim:
                raise QvlaInputError(f"calibration input {key!r} has rank {arr.ndim} in {f} but {ref.ndim} in {first_file}")
            for axis in range(1, arr.ndim):
                if arr.shape[axis] != ref.shape[axis]:
                    raise QvlaInputError(f"calibration input {key!r} has size {arr.shape[axis]} on axis {axis} in {f} "
                                         f"but {ref.shape[axis]} in {first_file}: the files of a buffer folder must "
                                         "agree on every axis but the sample axis 0")


def check_buffer_fits(arrays: Mapping[str, np.ndarray], model: ir.Model, where: str | os.PathLike) -> None:
    """After the signature checks: shared symbolic dimensions agree, Gather indices stay in range."""
    inputs = [v for v in model.graph.inputs if v.name not in model.graph.initializers and v.name in arrays]
    seen: dict[str, tuple[str, int, int]] = {}
    for value in inputs:
        if value.shape is None:
            continue
        arr = arrays[value.name]
        for axis, dim in enumerate(value.shape):
            name = None if isinstance(dim, int) else getattr(dim, "value", None)
            if axis == 0 or not name or axis >= arr.ndim:
                continue  # axis 0 counts samples; its agreement is checked with the sample counts
            size = arr.shape[axis]
            other = seen.setdefault(name, (value.name, axis, size))
            if other[2] != size:
                raise QvlaInputError(
                    f"calibration buffer {where}: {value.name!r} has size {size} on axis {axis} but {other[0]!r} has "
                    f"{other[2]} on axis {other[1]}, and the model names both dimension {name!r}")
    for value in inputs:
        arr = arrays[value.name]
        if not np.issubdtype(arr.dtype, np.integer) or arr.size == 0:
            continue
        low, high = int(arr.min()), int(arr.max())
        for node, rows in _gather_tables(value):
            if low < -rows or high >= rows:
                raise QvlaInputError(
                    f"calibration input {value.name!r} holds values in [{low}, {high}], but it indexes a table of {rows} "
                    f"rows (Gather {node.name or node.op_type!r}; valid indices {-rows}..{rows - 1})")


# ops every element of whose (first) input reaches the output unchanged
_INDEX_PASS_THROUGH = {"Reshape", "Flatten", "Squeeze", "Unsqueeze", "Identity", "Transpose", "Expand", "Concat", "Cast"}


def _gather_tables(value: ir.Value) -> list[tuple[ir.Node, int]]:
    """(Gather node, rows of its table) for every Gather whose indices carry `value`'s elements
    and whose table is a constant of known size on the gathered axis."""
    found, todo, seen = [], [value], set()
    while todo:
        v = todo.pop()
        for use in v.uses():
            node, idx = use.node, use.idx
            if id(node) in seen:
                continue
            if node.op_type == "Gather" and idx == 1 and node.domain in ("", "ai.onnx"):
                seen.add(id(node))
                table = node.inputs[0]
                if table is None or table.shape is None or table.const_value is None and table.producer() is None:
                    continue
                if table.const_value is None and table.producer().op_type != "Constant":
                    continue
                rank = len(table.shape)
                attr = node.attributes.get("axis")
                axis = attr.value if attr is not None else 0
                axis = axis + rank if axis < 0 else axis
                rows = table.shape[axis] if 0 <= axis < rank else None
                if isinstance(rows, int):
                    found.append((node, rows))
            elif node.op_type in _INDEX_PASS_THROUGH and node.domain in ("", "ai.onnx") and node.outputs:
                if node.op_type in ("Reshape", "Expand", "Squeeze", "Unsqueeze") and idx != 0:
                    continue  # the shape / axes operand, not the data
                if node.op_type == "Cast" and not _integer_cast(node):
                    continue
                seen.add(id(node))
                todo.append(node.outputs[0])
    return found


def _integer_cast(node: ir.Node) -> bool:
    to = node.attributes.get("to")
    try:
        return to is not None and ir.DataType(to.value).is_integer()
    except ValueError:
        return False
