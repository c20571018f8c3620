"""--cpu on a whole compile: each quantized linear's kernel from the deployment class's table.

`generic` (the default) is today's lowering byte for byte; a class with a table records each
linear's form, reason and rows in the report; a linear the table runs float keeps the QDQ model's
numbers and is not an error (`left_float`, exit 3), though the census counts it as not on an
integer kernel.
"""

import json

import numpy as np
import onnx_ir as ir
import pytest
import tiny_vla

import qvla_compiler.passes.lower_ort_cpu as lower_ort_cpu
from qvla_compiler.cli import main
from qvla_compiler.compiler import compile_model
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.kernel_choice import FORMS, TABLE_KEYS, KernelTable
from qvla_compiler.core.model_io import load_model
from ir_testing import block_model, rel_err, run_ort


def _bytes(model: ir.Model) -> bytes:
    return ir.serde.serialize_model(model).SerializeToString()


def _buffer(path, n=8):
    return CalibrationBuffer(tiny_vla.make_inputs(path, batch=n, seed=1))


def _block_buffer():
    return CalibrationBuffer({"ids": np.random.default_rng(0).integers(0, 16, (8, 6))})


def _float_table(cpu: str) -> KernelTable:
    """A table on which the static-A8 float form is 3x faster than every kernel (no class measured that)."""
    timing = {key: {"ratio": 3.0, "range": [2.9, 3.1]} for key in TABLE_KEYS}
    timing["qdq_float"] = {"ratio": 1.0, "range": [0.99, 1.01]}
    return KernelTable(cpu, cpu, tuple({"M": 8, "K": 256, "N": 256, "bits": b, "ratios": timing} for b in (4, 8)))


def test_cpu_generic_is_the_bytes_of_no_option_on_a_tiny_graph():
    plain = compile_model(block_model(), _block_buffer(), QuantConfig())
    for cpu in ("generic", "amx"):  # amx: no table measured, the generic rule
        result = compile_model(block_model(), _block_buffer(), QuantConfig(cpu=cpu))
        assert _bytes(result.model) == _bytes(plain.model)


def test_cpu_generic_is_the_bytes_of_no_option_on_a_tiny_vla(gr00t_dynamo_onnx):
    buf = _buffer(gr00t_dynamo_onnx)
    plain = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig())
    generic = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(cpu="generic"))
    assert _bytes(generic.model) == _bytes(plain.model)
    choices = [l["kernel_choice"] for l in generic.report["layers"] if l["quantized"]]
    assert choices and {c["form"] for c in choices} == {"int4_cast"}
    assert all(c["reason"].startswith("generic table") for c in choices)


def test_report_carries_each_quantized_linears_kernel_choice(gr00t_dynamo_onnx):
    buf = _buffer(gr00t_dynamo_onnx)
    result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(cpu="vnni", kept_float_weights="int8"))
    layers = result.report["layers"]
    quantized = [l for l in layers if l["quantized"] or l["weight_only"]]
    assert any(l["weight_only"] for l in quantized)
    for l in layers:
        assert ("kernel_choice" in l) == (l in quantized), l["name"]
    for l in quantized:
        choice = l["kernel_choice"]
        assert choice["form"] in FORMS and choice["reason"].startswith("vnni table: M=")
        # the export's batch axis is symbolic: rows per sample from the float run over the buffer
        assert isinstance(choice["rows"], int) and choice["rows"] >= 1
        assert (choice["form"] != "float") if l["weight_only"] else True
    # the same command, the same bytes
    again = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(cpu="vnni", kept_float_weights="int8"))
    assert _bytes(again.model) == _bytes(result.model)


def test_without_a_buffer_rows_are_unknown_and_the_generic_rule_holds(gr00t_dynamo_onnx):
    result = compile_model(load_model(gr00t_dynamo_onnx), None, QuantConfig(bits="w4a16", cpu="vnni"))
    choices = [l["kernel_choice"] for l in result.report["layers"] if l["weight_only"] or l["quantized"]]
    assert choices and all(c["form"] == "matmul_nbits" and "rows unknown" in c["reason"] for c in choices)


def test_linears_the_table_runs_float_keep_the_qdq_numbers_and_are_not_left_float(gr00t_dynamo_onnx, monkeypatch):
    monkeypatch.setattr(lower_ort_cpu, "kernel_table", lambda config: _float_table(config.cpu))
    buf = _buffer(gr00t_dynamo_onnx)
    result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(cpu="vnni", fuse=False))
    selected = [l for l in result.report["layers"] if l["quantized"]]
    assert selected and all(l["kernel_choice"]["form"] == "float" and not l["on_integer_kernel"] for l in selected)
    census = result.report["census"]
    assert census["on_integer_kernel"] == 0 and census["float_by_kernel_table"] == len(selected)
    assert result.left_float == []
    qdq = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(target="qdq"))
    # the QDQ model's numbers: the weights' DequantizeLinear folded, float rounding apart
    assert rel_err(run_ort(result.model, buf.arrays)[0], run_ort(qdq.model, buf.arrays)[0]) < 1e-5


def test_cli_summary_says_how_many_the_table_ran_float_and_exits_0(gr00t_dynamo_onnx, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(lower_ort_cpu, "kernel_table", lambda config: _float_table(config.cpu))
    calib = tmp_path / "calib.npz"
    np.savez(calib, **tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=4, seed=1))
    out, report = tmp_path / "out.onnx", tmp_path / "report.json"
    argv = [str(gr00t_dynamo_onnx), "--calib", str(calib), "-o", str(out), "--report", str(report), "--cpu", "vnni"]
    assert main(argv) == 0
    assert out.exists()
    selected = json.loads(report.read_text())["census"]["selected"]
    assert f"0 on an ORT integer kernel ({selected} float MatMul by the vnni kernel table" in capsys.readouterr().out


def test_cpu_auto_is_refused_with_the_reason():
    with pytest.raises(QvlaInputError, match="would depend on the machine that compiles"):
        QuantConfig(cpu="auto")
