"""qvla-compile on a VLA-shaped model stored in float16 (and, through the API, bfloat16).

The tiny GR00T-style export is converted to float16 / bfloat16 as a whole (weights, inputs,
outputs, every intermediate type): the compiled model keeps that type and interface, its scales are
in that type, and ORT's integer kernels run behind Casts (passes/lower_ort_cpu.py).
"""

import json

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
import pytest
import tiny_vla

from qvla_compiler.cli import main
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.probes import as_float32, make_session
from qvla_compiler.core.float_types import convert_float_type, graph_float_types, np_dtype

TYPES = {"float16": ir.DataType.FLOAT16, "bfloat16": ir.DataType.BFLOAT16}


def _converted(path, dtype: str, out_dir):
    model = ir.load(str(path))
    convert_float_type(model, ir.DataType.FLOAT, TYPES[dtype])
    out = out_dir / f"model.{dtype}.onnx"
    ir.save(model, str(out))
    return out


def _feeds(path, dtype: str, batch: int, seed: int) -> dict[str, np.ndarray]:
    feeds = tiny_vla.make_inputs(path, batch=batch, seed=seed)
    return {k: v.astype(np_dtype(TYPES[dtype])) if v.dtype == np.float32 else v for k, v in feeds.items()}


def _rel(y, ref):
    return float(np.abs(y - ref).mean() / np.abs(ref).mean())


def _reference(fp32_path, feeds):
    """The float32 model's actions on the (rounded) low-precision inputs."""
    session = ort.InferenceSession(str(fp32_path), providers=["CPUExecutionProvider"])
    return session.run(None, {k: as_float32(v) for k, v in feeds.items()})[0]


@pytest.mark.parametrize("bits,target,bound", [("w4a8", "ort-cpu", 0.15), ("w8a16", "ort-cpu", 0.02), ("w4a4", "qdq", 0.3)])
def test_float16_model_compiles_in_its_own_type(gr00t_dynamo_onnx, tmp_path, bits, target, bound):
    src = _converted(gr00t_dynamo_onnx, "float16", tmp_path)
    buf = tmp_path / "calib.npz"
    np.savez(buf, **_feeds(gr00t_dynamo_onnx, "float16", 8, 1))
    out, report = tmp_path / "out.onnx", tmp_path / "report.json"
    assert main([str(src), "--calib", str(buf), "-o", str(out), "--report", str(report), "--bits", bits,
                 "--target", target]) == 0
    r = json.loads(report.read_text())
    dtype = r["dtype"]
    assert dtype["model"] == "float16" and dtype["scales"] == "float16"
    census = r["census"]
    if target == "ort-cpu":
        assert census["selected"] == census["on_integer_kernel"] > 0
        # one Cast back per quantized linear, one float32 Cast per distinct input they read
        assert census["selected"] < dtype["kernel_casts"] < 2 * census["selected"]
    else:
        assert dtype["kernel_casts"] == 0
    # float16 Q/DQ need opset 19, INT4 21: every one of these compiles converts the opset-18 export
    assert dtype.get("opset_converted_from") == 18
    onnx.checker.check_model(str(out), full_check=True)
    compiled = ir.load(str(out))
    assert graph_float_types(compiled) <= {ir.DataType.FLOAT16, ir.DataType.FLOAT}
    assert {v.dtype for v in compiled.graph.outputs} == {ir.DataType.FLOAT16}
    scales = [n.inputs[1] for n in compiled.graph if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    if target == "qdq":
        assert scales and {s.const_value.dtype for s in scales} == {ir.DataType.FLOAT16}
    feeds = _feeds(gr00t_dynamo_onnx, "float16", 4, 7)
    y = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    assert y.dtype == np.float16
    assert _rel(y.astype(np.float32), _reference(gr00t_dynamo_onnx, feeds)) < bound


def test_bfloat16_model_compiles_for_ort_cpu_with_its_interface(gr00t_dynamo_onnx, tmp_path):
    """No ORT CPU kernel computes bfloat16: the ort-cpu output computes in float32 between Casts at
    its bfloat16 inputs and outputs; the qdq output stays bfloat16 (scales too). Through the API:
    the converted tiny model has a Sin in bfloat16, which the ONNX checker (the CLI's input
    validation) refuses for opset 18."""
    from qvla_compiler import QuantConfig, compile_model

    src = _converted(gr00t_dynamo_onnx, "bfloat16", tmp_path)
    buffer = CalibrationBuffer(_feeds(gr00t_dynamo_onnx, "bfloat16", 8, 1))
    feeds = _feeds(gr00t_dynamo_onnx, "bfloat16", 4, 7)
    ref = _reference(gr00t_dynamo_onnx, feeds)
    for target in ("ort-cpu", "qdq"):
        result = compile_model(ir.load(str(src)), buffer, QuantConfig(bits="w4a8", target=target))
        dtype, census = result.report["dtype"], result.report["census"]
        assert dtype["model"] == "bfloat16" and dtype["scales"] == "bfloat16"
        graph = result.model.graph
        assert {v.dtype for v in [*graph.inputs, *graph.outputs] if v.dtype in TYPES.values()} == {ir.DataType.BFLOAT16}
        if target == "ort-cpu":
            assert dtype["compute"] == "float32" and dtype["kernel_casts"] == 4  # 3 float inputs, 1 output
            assert census["selected"] == census["on_integer_kernel"] > 0
            assert not any(v.const_value.dtype == ir.DataType.BFLOAT16 for v in graph.initializers.values())
        else:
            scales = [n.inputs[1] for n in graph if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
            assert {s.const_value.dtype for s in scales} == {ir.DataType.BFLOAT16}
        y = make_session(result.model).run(None, feeds)[0]  # qdq: ORT runs its float32 copy
        assert _rel(as_float32(y), ref) < 0.15
