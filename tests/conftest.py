"""Shared fixtures: ONNX exports of the tiny VLA-shaped torch models in fixtures/tiny_vla.py.

An export is made once and kept in pytest's cache directory (.pytest_cache/d/tiny_vla); its file
name carries a hash of tiny_vla.py, the torch/onnxscript versions and the export arguments, so
an edit re-exports. `--cache-clear` forces fresh exports; with `-p no:cacheprovider` they go to
the session's tmp_path_factory instead. Test modules can `import tiny_vla` (this file puts
fixtures/ on sys.path) for make_inputs, true_role_region, module_path_of and live_linear_paths.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# headless rendering whichever test imports mujoco first (the envs set it too, but only if they come first)
os.environ.setdefault("MUJOCO_GL", "egl")

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

import tiny_vla  # noqa: E402


@pytest.fixture(scope="session")
def tiny_vla_export(request, tmp_path_factory):
    """Factory: tiny_vla_export("gr00t" | "pi0", dynamo=True, opset=18, optimize=True, **model_kwargs)
    -> Path of the exported .onnx. model_kwargs: precompute_cross_kv (gr00t), adarms (pi0.5)."""
    cache = getattr(request.config, "cache", None)
    root = Path(cache.mkdir("tiny_vla")) if cache is not None else tmp_path_factory.mktemp("tiny_vla")

    def export(kind: str = "gr00t", dynamo: bool = True, opset: int = 18, optimize: bool = True, **model_kwargs) -> Path:
        return tiny_vla.cached_export(kind, root, dynamo=dynamo, opset=opset, optimize=optimize, **model_kwargs)

    return export


@pytest.fixture(scope="session")
def gr00t_dynamo_onnx(tiny_vla_export) -> Path:
    return tiny_vla_export("gr00t", dynamo=True)


@pytest.fixture(scope="session")
def gr00t_legacy_onnx(tiny_vla_export) -> Path:
    return tiny_vla_export("gr00t", dynamo=False)


@pytest.fixture(scope="session")
def pi0_dynamo_onnx(tiny_vla_export) -> Path:
    return tiny_vla_export("pi0", dynamo=True)


@pytest.fixture(scope="session")
def pi0_legacy_onnx(tiny_vla_export) -> Path:
    return tiny_vla_export("pi0", dynamo=False)


@pytest.fixture(scope="session", params=["gr00t-dynamo", "gr00t-legacy", "pi0-dynamo", "pi0-legacy"])
def vla_onnx(request, tiny_vla_export) -> Path:
    """Each of the four opset-18 exports in turn."""
    kind, flavor = request.param.split("-")
    return tiny_vla_export(kind, dynamo=flavor == "dynamo")
