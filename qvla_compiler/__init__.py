"""qvla: QuantVLA post-training quantization of VLA policies as ONNX graph passes.

The Python entry point mirrors ``qvla-compile``::

    from qvla_compiler import QuantConfig, compile_model, load_calibration_buffer, load_model, save_model

    model = load_model("model.onnx")
    buffer = load_calibration_buffer("buffer.npz", model)
    result = compile_model(model, buffer, QuantConfig(bits="w4a8"))  # rewrites `model` in place
    if result.left_float:  # selected linears that did not land on an integer kernel (CLI: exit 3)
        raise RuntimeError(result.left_float)
    save_model(result.model, "model.w4a8.onnx")  # result.report is what --report writes

Names are imported on first use, so ``import qvla_compiler.core.atomic`` (training, envs) does not pull
in ONNX, onnx-ir and ONNX Runtime.
"""

from __future__ import annotations

import importlib
import importlib.metadata

try:
    __version__ = importlib.metadata.version("qvla")  # one version: pyproject.toml's
except importlib.metadata.PackageNotFoundError:  # a source tree on sys.path, not installed
    __version__ = "0+unknown"

_PUBLIC = {
    "QuantConfig": "qvla_compiler.core.config",
    "QvlaInputError": "qvla_compiler.core.errors",
    "CompileResult": "qvla_compiler.compiler",
    "compile_model": "qvla_compiler.compiler",
    "analyze": "qvla_compiler.compiler",
    "CalibrationBuffer": "qvla_compiler.core.calib_buffer",
    "load_calibration_buffer": "qvla_compiler.core.calib_buffer",
    "load_model": "qvla_compiler.core.model_io",
    "save_model": "qvla_compiler.core.model_io",
}
__all__ = ["__version__", *_PUBLIC]


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'qvla_compiler' has no attribute {name!r}")
