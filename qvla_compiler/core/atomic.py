"""Write a file so that readers see either nothing or the complete file, never a partial one."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from qvla_compiler.core import leftovers


def umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside `path` (`.<name>.qvla-<pid>-...`, core.leftovers: a killed
    run's is removed by the next write there); on success it is renamed to `path`, else removed.

    `suffix` keeps writers that choose a format from the extension (np.savez adds ".npz") happy.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = leftovers.mkstemp(f".{path.name}.qvla-", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp's 0600 must not make the output private
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | os.PathLike, payload: dict) -> None:
    """`payload` as indented JSON with a trailing newline, all or nothing."""
    write_text_atomic(path, json.dumps(payload, indent=2) + "\n")


def save_npz_atomic(path: str | os.PathLike, arrays: dict, compressed: bool = False) -> None:
    """`arrays` as an .npz (deflated if `compressed`), all or nothing."""
    with atomic_path(path, suffix=".npz") as tmp:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
