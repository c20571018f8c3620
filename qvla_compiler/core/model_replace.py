"""Replacing a model and its external-data file: a failure or a kill at any instant leaves the
complete old pair or the complete new one, never the old model reading the new data.

The new pair is first written complete into a staging folder beside the destination. The new data
keeps its documented name `<model>.data`, so when the old model reads a file of that name, the old
model is moved off it first: the old data gets a second name `.<model>.data.qvla-old-<pid>-...`
(a hard link; a copy where links are not supported) and the old model is replaced by a copy of
itself that reads that name. Then the new data is renamed into place, then the new model (the
commit), then the second name is removed. Every step is one atomic rename or a new name, and
after each the model at the destination reads the data it was written with. A failure before the
commit puts the original old model file (kept by a hard link) and its data back under their
names; a kill leaves a consistent pair, and the next save there removes the leftovers (a second
name only once no model reads it; core.leftovers).
"""

from __future__ import annotations

import contextlib
import mmap
import os
import shutil
import stat
import uuid
from pathlib import Path

import onnx

from qvla_compiler.core import leftovers

_SCAN_ABOVE = 64 * 2**20  # a bigger old model is searched for the data file's name before it is parsed


def replace_model(staging: Path, path: Path, data: Path | None) -> None:
    """Move `staging/<path.name>` onto `path` and, if `data` is given, `staging/<data.name>` onto
    `data`, by the protocol of the module docstring."""
    if data is None:
        os.replace(staging / path.name, path)
        return
    _sweep_second_names(path, data)
    second = _move_old_model_off(staging, path, data) if _old_model_reads(path, data) else None
    try:
        os.replace(staging / data.name, data)
        os.replace(staging / path.name, path)  # the commit
    except BaseException:
        if second is not None:
            _restore(staging, path, data, second)
        raise
    if second is not None:
        with contextlib.suppress(OSError):
            os.unlink(second)
    _sweep_second_names(path, data)


def _second_prefix(data: Path) -> str:
    return f".{data.name}.qvla-old-"


def _move_old_model_off(staging: Path, path: Path, data: Path) -> Path:
    """Give the old data a second name and make the old model read it; returns that name."""
    second = data.with_name(leftovers.owner_prefix(_second_prefix(data)) + uuid.uuid4().hex[:8])
    _link_or_copy(data, second)
    original = staging / "old.onnx"  # the original old model file, for a restore
    try:
        _link_or_copy(path, original)
        relinked = staging / "old-relinked.onnx"
        relinked.write_bytes(_relinked(path, data, second.name))
        os.chmod(relinked, stat.S_IMODE(os.stat(path, follow_symlinks=False).st_mode))
        os.replace(relinked, path)
    except BaseException:
        if not original.exists() or os.path.samefile(path, original):  # the model still reads `data`
            with contextlib.suppress(OSError):
                os.unlink(second)
        raise
    return second


def _restore(staging: Path, path: Path, data: Path, second: Path) -> None:
    """The original old model and its data back under their names, unless the commit happened
    (the state is read from the staging folder: an interrupt may come right after a rename). A
    step that fails stops the restore where the pair is still whole (the model reads `second`)."""
    if not (staging / path.name).exists():  # committed: the new pair is whole
        return
    with contextlib.suppress(OSError):
        if not (staging / data.name).exists():  # the new data is in place: the old data back under its name
            _link_or_copy(second, staging / "old.data")
            os.replace(staging / "old.data", data)
        os.replace(staging / "old.onnx", path)
        os.unlink(second)


def _link_or_copy(src: Path, dst: Path) -> None:
    """A second name for `src` (a symlink itself, not its target)."""
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:  # a file system without hard links
        shutil.copy2(src, dst, follow_symlinks=False)


def _external_locations(proto: onnx.ModelProto):
    from qvla_compiler.core.model_io import proto_tensors  # late: model_io imports this module

    for tensor in proto_tensors(proto.graph):
        if tensor.data_location == onnx.TensorProto.EXTERNAL:
            yield from (e for e in tensor.external_data if e.key == "location")


def _reads(path: Path) -> set[Path]:
    """The files the model at `path` reads external data from (none if it is not a readable model)."""
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception:
        return set()
    return {(path.parent / e.value).resolve() for e in _external_locations(proto)}


def _old_model_reads(path: Path, data: Path) -> bool:
    """Whether the model at `path` reads `data` (a big model is first searched for the name, so a
    big inline model is not parsed)."""
    with contextlib.suppress(OSError, ValueError):  # ValueError: mmap of an empty file
        if path.stat().st_size > _SCAN_ABOVE:
            with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(data.name.encode()) < 0:
                    return False
        return data.resolve() in _reads(path)
    return False


def _relinked(path: Path, data: Path, name: str) -> bytes:
    """The model at `path` with every external-data location that reads `data` set to `name`."""
    proto = onnx.load(str(path), load_external_data=False)
    for entry in _external_locations(proto):
        if (path.parent / entry.value).resolve() == data.resolve():
            entry.value = name
    return proto.SerializeToString()


def _sweep_second_names(path: Path, data: Path) -> None:
    """Second names of the old data that dead runs left and that no model at `path` reads."""
    leftovers.sweep(path.parent, _second_prefix(data), keep=lambda p: p.resolve() in _reads(path))
