"""The package's Python entry point: what the module docstring shows works, lazily imported."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import onnx

import qvla_compiler
import tiny_vla


def test_docstring_flow_compiles_and_saves(gr00t_dynamo_onnx, tmp_path):
    from qvla_compiler import QuantConfig, compile_model, load_calibration_buffer, load_model, save_model

    np.savez(tmp_path / "buffer.npz", **tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=8, seed=1))
    model = load_model(gr00t_dynamo_onnx)
    result = compile_model(model, load_calibration_buffer(tmp_path / "buffer.npz", model), QuantConfig(bits="w4a8"))
    save_model(result.model, tmp_path / "model.w4a8.onnx")
    onnx.checker.check_model(str(tmp_path / "model.w4a8.onnx"))
    census = result.report["census"]
    assert census["selected"] == census["on_integer_kernel"] > 0 and not result.left_float


def test_public_names_and_lazy_import():
    assert set(qvla_compiler.__all__) >= {"QuantConfig", "compile_model", "load_model", "save_model",
                                          "load_calibration_buffer", "QvlaInputError", "__version__"}
    assert qvla_compiler.__version__ and "compile_model" in dir(qvla_compiler)
    try:
        qvla_compiler.no_such_name
    except AttributeError as e:
        assert "no_such_name" in str(e)
    else:
        raise AssertionError("unknown attribute did not raise")
    # importing a light submodule must not import the ONNX stack
    code = "import sys, qvla_compiler.core.atomic; print('onnx' in sys.modules or 'onnxruntime' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
