"""Temporary files and folders named after the process that owns them; a dead process's are removed.

Every temporary file or folder qvla creates is named `<prefix><pid>-<host>-<random><suffix>`:
`pid` is the creating process, `host` a tag of this machine and pid namespace (a pid means
nothing on another host or in another container sharing the folder). Creating one (`mkdtemp`,
`mkstemp`) first removes, in the same folder, the entries of that prefix and suffix whose process
is gone (os.kill(pid, 0) raises ProcessLookupError), which carry this host's tag and belong to
this user: what a run killed by SIGKILL or a power loss left behind. `sweep_tmpdir` does the same
for the prefixes qvla uses in TMPDIR, at the start of every command. A live process's entries,
another user's and another host's are kept.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import re
import shutil
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path

# what qvla creates in TMPDIR (core.probes' weight folder; the census's optimized-model folder)
TMPDIR_PREFIXES = ("qvla-weights-", "qvla-census-")


@functools.cache
def host_tag() -> str:
    """6 hex digits naming this host and pid namespace."""
    try:
        namespace = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        namespace = 0
    return hashlib.sha1(f"{socket.gethostname()}:{namespace}".encode()).hexdigest()[:6]


def owner_prefix(prefix: str, pid: int | None = None) -> str:
    """The start of a name owned by `pid` (default: this process)."""
    return f"{prefix}{os.getpid() if pid is None else pid}-{host_tag()}-"


def process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):  # another user's process; no pid that large: keep it
        return True
    return True


def _owner(name: str, prefix: str, suffix: str) -> int | None:
    """The pid in `name` when it is one of ours of this host, else None."""
    pattern = rf"{re.escape(prefix)}(\d+)-{host_tag()}-[A-Za-z0-9_]+{re.escape(suffix)}"
    match = re.fullmatch(pattern, name)
    return int(match.group(1)) if match else None


def sweep(folder: str | os.PathLike, prefix: str, suffix: str = "",
          keep: Callable[[Path], bool] = lambda path: False) -> list[Path]:
    """Remove the dead processes' entries `<prefix><pid>-<host>-*<suffix>` of `folder` (module
    docstring) unless `keep(path)`; returns what was removed. Never raises."""
    removed = []
    with contextlib.suppress(OSError):
        for entry in os.scandir(folder):
            pid = _owner(entry.name, prefix, suffix)
            if pid is None or process_alive(pid) or _foreign(entry) or keep(Path(entry.path)):
                continue
            if _remove(entry):
                removed.append(Path(entry.path))
    return removed


def _foreign(entry: os.DirEntry) -> bool:
    try:
        return entry.stat(follow_symlinks=False).st_uid != os.getuid()
    except OSError:
        return True


def _remove(entry: os.DirEntry) -> bool:
    try:
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path)
        else:
            os.unlink(entry.path)
        return True
    except OSError:
        return False


def sweep_tmpdir() -> None:
    """Remove the dead processes' qvla folders from TMPDIR."""
    for prefix in TMPDIR_PREFIXES:
        sweep(tempfile.gettempdir(), prefix)


def mkdtemp(prefix: str, dir: str | os.PathLike | None = None) -> str:
    """tempfile.mkdtemp named after this process, after sweeping `dir` (default TMPDIR)."""
    sweep(dir or tempfile.gettempdir(), prefix)
    return tempfile.mkdtemp(prefix=owner_prefix(prefix), dir=dir)


def mkstemp(prefix: str, suffix: str = "", dir: str | os.PathLike | None = None) -> tuple[int, str]:
    """tempfile.mkstemp named after this process, after sweeping `dir` (default TMPDIR)."""
    sweep(dir or tempfile.gettempdir(), prefix, suffix)
    return tempfile.mkstemp(prefix=owner_prefix(prefix), suffix=suffix, dir=dir)


@contextlib.contextmanager
def temporary_directory(prefix: str, dir: str | os.PathLike | None = None):
    """tempfile.TemporaryDirectory named after this process (for `with`)."""
    path = mkdtemp(prefix, dir)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
