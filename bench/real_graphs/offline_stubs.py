"""The offline environment: no hub access, and an import stub for torchvision when the installed one
cannot load (the only wheels reachable are CUDA builds; none of the four policies calls it)."""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys
import types

LEROBOT_VERSION = "0.4.4"


class _StubModule(types.ModuleType):
    """A module whose every attribute is a sub-module or a class that raises when instantiated."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        if name[:1].isupper():
            def unavailable(*_args, _where=f"{self.__name__}.{name}", **_kwargs):
                raise RuntimeError(f"{_where} is not available: torchvision is stubbed (see bench/real_graphs/offline_stubs.py)")
            value = type(name, (), {"__init__": unavailable})
        else:
            value = _StubModule(f"{self.__name__}.{name}")
            value.__path__ = []
        setattr(self, name, value)
        return value


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self, root: str):
        self.root = root

    def find_spec(self, fullname, path, target=None):
        if fullname == self.root or fullname.startswith(self.root + "."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        pass


def prepare_offline_imports() -> None:
    """No hub access; a torchvision stub when the installed one cannot load (or none is)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    if any(isinstance(f, _StubFinder) for f in sys.meta_path):
        return
    try:
        import torchvision  # noqa: F401
    except Exception:  # missing, or a CUDA build failing to register its ops on the CPU torch
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        sys.meta_path.insert(0, _StubFinder("torchvision"))


def lerobot_available() -> str | None:
    """None when lerobot (the version this bench targets) imports, else the reason it does not."""
    prepare_offline_imports()
    try:
        import lerobot
    except Exception as exc:
        return f"lerobot is not importable: {type(exc).__name__}: {exc}"
    version = getattr(lerobot, "__version__", None)
    if version is None:
        from importlib.metadata import version as dist_version
        version = dist_version("lerobot")
    if version != LEROBOT_VERSION:
        return f"lerobot {version} is installed; this bench targets {LEROBOT_VERSION}"
    return None

