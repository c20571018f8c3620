"""The resume rule, written once for every stage.

A stage's result is one small JSON file under --out holding a key: a hash of the command the step
stands for and of the sha256 of every input file (for a compiled model also of the compiler's own
sources). With --resume a step whose file holds the same key, and whose artifacts in --build still
exist, is skipped; anything whose inputs changed is redone, and so is everything downstream of it
(their keys contain those hashes). The keys are those of the committed bench/results/: a change to
how one is computed makes every committed result count as not done.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.hashing import file_sha256

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", flush=True)


_SHA_CACHE: dict[tuple, str] = {}


def sha256(path) -> str:
    """sha256 of a file (cached by path, size and mtime: a run hashes each model once)."""
    st = os.stat(path)
    key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        _SHA_CACHE[key] = file_sha256(path)
    return _SHA_CACHE[key]


_NOT_COMPILER = {"__init__.py", "plots.py"}  # no effect on a compiled model


@functools.cache
def compiler_digest() -> str:
    """sha256 of the compiler's sources (qvla_compiler/ and its sub-folders, passes/,
    bench/baselines.py): a compiled model is redone when the code that made it changes, e.g. a
    default such as head rotation."""
    h = hashlib.sha256()
    for f in sorted([*(REPO / "qvla_compiler").rglob("*.py"), *(REPO / "passes").glob("*.py"), BENCH / "baselines.py"]):
        if not f.name.endswith("_test.py") and f.name not in _NOT_COMPILER:
            h.update(str(f.relative_to(REPO)).encode() + f.read_bytes())
    return h.hexdigest()[:20]


def stage_key(command: list[str], inputs: dict[str, str]) -> str:
    blob = json.dumps({"command": [str(c) for c in command], "inputs": inputs}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def pool_key(suites, parts: dict) -> str:
    """A config's pooled result: keyed by its suites and the keys of their results."""
    return stage_key(["pool", *suites], {s: p["key"] for s, p in parts.items()})


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, payload)


def done(resume: bool, path: Path, key: str, artifacts: Iterable = ()) -> dict | None:
    """The step's previous result if ``resume`` and it is still valid: the same key, and every
    artifact present; an artifact given as (path, field) must also still be the file the result
    recorded (its sha256 in ``field``): a key covers a step's inputs, not the code that made its
    output, so a file left in --build by other code would otherwise pass for this result's."""
    if not resume:
        return None
    prev = read_json(path)
    if prev is None or prev.get("key") != key:
        return None
    for a in artifacts:
        file, field = a if isinstance(a, tuple) else (a, None)
        if not Path(file).exists() or (field is not None and sha256(file) != prev.get(field)):
            return None
    return prev


def run_once(b, path: Path, key: str, make: Callable[[], dict | None], artifacts: Iterable = (),
             message: str | None = None) -> dict | None:
    """One resumable step: skipped (None) when ``done``; else ``message`` is logged, ``make()``
    builds the payload, which must carry ``key``, and it is written atomically to ``path``.
    ``make()`` may return None: nothing is written (the step could not run yet)."""
    artifacts = list(artifacts)
    if done(b.args.resume, path, key, artifacts) is not None:
        return None
    if message:
        log(message)
    payload = make()
    if payload is None:
        return None
    if payload.get("key") != key:
        raise RuntimeError(f"bench: the result for {path} lacks its resume key")
    write_json(path, payload)
    return payload
