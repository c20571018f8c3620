"""Reading .npz files within bounds: every member's sizes and header before any of its data.

`open_regular` opens a file only if it is a regular file, checked on the open descriptor (opened
non-blocking, so a FIFO never hangs the read). `read_members` reads an .npz's zip directory and
each member's .npy header (shape, dtype, order) without inflating the data, and refuses, naming
the file, the member and the sizes: a member that is not `.npy` (by name or header), an object
dtype (a pickle), a header whose data the member cannot hold, and (unless `trusted`) a member of
more than RATIO_MIN_BYTES inflating more than MAX_RATIO times (recorded arrays stay far below it;
a zip bomb does not). `Member.read_into` then inflates one member straight into the caller's
array in 1 MiB chunks, so reading costs the arrays themselves and no second copy (a Fortran-order
member is read whole, then transposed into place).
Every refusal is a QvlaInputError (one line, exit status 2).
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import zipfile
import zlib
from pathlib import Path
from typing import BinaryIO

import numpy as np

from qvla_compiler.core.errors import QvlaInputError

MAX_RATIO = 200  # declared / compressed size of one member
RATIO_MIN_BYTES = 64 * 2**20  # smaller members may compress as well as they like
_CHUNK = 2**20
TRUST_HINT = "--calib-max-mb MB"  # how a user gives a buffer an explicit byte limit
_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def file_kind(mode: int) -> str | None:
    """What a non-regular file is ("a FIFO", ...); None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _KINDS if test(mode)), "a special file")


def open_regular(path: Path, what: str) -> BinaryIO:
    """`path` opened for reading, refused unless it is a regular file (module docstring)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise QvlaInputError(f"{what} {path} cannot be opened: {exc.strerror}") from exc
    kind = file_kind(os.fstat(fd).st_mode)
    if kind is not None:
        os.close(fd)
        raise QvlaInputError(f"{what} {path} is {kind}, not a regular file; refusing to read it")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def size_text(n: int) -> str:
    """A byte count for a message: bytes below 1 MiB, else MiB."""
    return f"{n} bytes" if n < 2**20 else f"{n / 2**20:.1f} MiB"


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """An array before it is read: the shape and dtype a header declares."""

    shape: tuple[int, ...]
    dtype: np.dtype

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


@dataclasses.dataclass(frozen=True)
class Member(ArraySpec):
    """One .npy member of an .npz, as its header declares it."""

    file: Path
    name: str  # the zip member's name; the key is it without ".npy"
    fortran_order: bool
    header_bytes: int

    @property
    def key(self) -> str:
        return self.name[: -len(".npy")]

    def read_into(self, out: np.ndarray, zf: zipfile.ZipFile) -> None:
        """Inflate the data into `out` (C-contiguous, `shape`, a dtype of `dtype`'s itemsize);
        `zf` is this member's file (`open_npz`)."""
        target = np.empty(self.shape[::-1], out.dtype) if self.fortran_order else out
        view = memoryview(target.reshape(-1).view(np.uint8))
        try:
            with zf.open(self.name) as src:
                src.read(self.header_bytes)
                pos = 0
                while pos < len(view):
                    got = src.readinto(view[pos: pos + _CHUNK])
                    if not got:
                        raise QvlaInputError(f"calibration buffer {self.file}: member {self.name!r} ends after "
                                             f"{pos} of its {len(view)} data bytes")
                    pos += got
        except (zipfile.BadZipFile, EOFError, OSError, zlib.error) as exc:
            raise QvlaInputError(f"calibration buffer {self.file} is not a readable .npz "
                                 f"({type(exc).__name__}: {exc})") from exc
        if self.fortran_order:
            out[...] = target.T


def open_npz(path: Path, what: str = "calibration buffer") -> zipfile.ZipFile:
    """The .npz at `path` (a regular file) as a zip; refused if it is not one."""
    f = open_regular(path, what)
    try:
        return zipfile.ZipFile(f)
    except Exception as exc:  # BadZipFile, OSError, ...
        f.close()
        raise QvlaInputError(f"{what} {path} is not a readable .npz ({type(exc).__name__})") from exc


def read_members(path: Path, trusted: bool = False) -> dict[str, Member]:
    """key -> Member of every member of the .npz at `path`, headers only (module docstring)."""
    with open_npz(path) as zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise QvlaInputError(f"calibration buffer {path} holds member {twice[0]!r} more than once")
        members = [_member(path, zf, info, trusted) for info in infos]
    return {m.key: m for m in members}


def _member(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, trusted: bool) -> Member:
    where = f"calibration buffer {path}: member {info.filename!r}"
    if not info.filename.endswith(".npy"):
        raise QvlaInputError(f"{where} is not a .npy array; an .npz holds one .npy array per model input")
    ratio = info.file_size / max(info.compress_size, 1)
    if not trusted and info.file_size > RATIO_MIN_BYTES and ratio > MAX_RATIO:
        raise QvlaInputError(f"{where} inflates {size_text(info.compress_size)} to {size_text(info.file_size)} "
                             f"(ratio {ratio:.0f}, more than {MAX_RATIO}): not a recorded buffer (a zip bomb?); an "
                             f"explicit byte limit ({TRUST_HINT}) reads it anyway")
    try:
        with zf.open(info) as f:
            version = np.lib.format.read_magic(f)
            if version not in _HEADER_READERS:
                raise ValueError(f"unsupported .npy format version {version}")
            shape, fortran_order, dtype = _HEADER_READERS[version](f)
            header = f.tell()
    except Exception as exc:  # ValueError (no .npy magic, a bad header), BadZipFile, zlib.error, ...
        raise QvlaInputError(f"{where} is not a readable .npy array ({type(exc).__name__}: {exc})") from exc
    member = Member(tuple(shape), dtype, path, info.filename, fortran_order, header)
    if dtype.hasobject:
        raise QvlaInputError(f"{where} holds Python objects (dtype {dtype}); only numeric arrays are read")
    if header + member.nbytes > info.file_size:
        raise QvlaInputError(f"{where} declares shape {list(shape)} of {dtype} ({size_text(member.nbytes)}), but "
                             f"the member holds only {size_text(info.file_size - header)} of data")
    return member
