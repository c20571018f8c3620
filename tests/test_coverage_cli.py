"""Coverage through the command line (passes/check_coverage.py): one note per gap on stderr, the
summary line's count of `other` linears, --strict (exit 3, nothing written), and a stderr holding
only qvla-compile lines (ONNX Runtime's own log silenced)."""

import json
import os

import numpy as np
import onnx_ir as ir
import pytest

from qvla_compiler.cli import main
from ir_testing import block_model


@pytest.fixture
def paths(tmp_path):
    def make(**kwargs):
        model = tmp_path / "model.onnx"
        ir.save(block_model(**kwargs), model)
        buf = tmp_path / "buf.npz"
        np.savez(buf, ids=np.random.default_rng(0).integers(0, 16, (4, 5)))
        return model, buf

    return make


def _lines(text):
    return [l for l in text.splitlines() if l.strip()]


def test_gaps_are_notes_and_the_summary_counts_other_linears(paths, tmp_path, capfd):
    model, buf = paths(act="Sin")  # fc1 -> Sin -> fc2: the MLP is not found
    out, report = tmp_path / "o.onnx", tmp_path / "r.json"
    assert main([str(model), "--calib", str(buf), "-o", str(out), "--report", str(report)]) == 0
    captured = capfd.readouterr()
    err = _lines(captured.err)
    assert err and all(l.startswith("qvla-compile: note: coverage: ") for l in err), err
    assert len(err) == 3 and any("fc1" in l for l in err) and any("fc2" in l for l in err)
    [summary] = [l for l in _lines(captured.out) if "linears quantized" in l]
    assert summary.startswith("qvla-compile: 4 of 7 linears quantized (w4a8, llm+dit-mlp; 3 other: 3 llm); ")
    coverage = json.loads(report.read_text())["coverage"]
    assert not coverage["ok"] and coverage["roles_other"] == 3 and len(coverage["gaps"]) == 3
    assert {g["kind"] for g in coverage["gaps"]} == {"mlp_missing", "unclassified_linear"}
    assert out.exists()


def test_strict_exits_3_and_writes_nothing(paths, tmp_path, capfd):
    model, buf = paths(act="Sin")
    before = sorted(os.listdir(tmp_path))
    argv = [str(model), "--calib", str(buf), "-o", str(tmp_path / "o.onnx"), "--report", str(tmp_path / "r.json"),
            "--plot", str(tmp_path / "plots"), "--strict"]
    assert main(argv) == 3
    err = _lines(capfd.readouterr().err)
    assert all(l.startswith("qvla-compile: ") for l in err), err
    assert err[-1].startswith("qvla-compile: error: --strict: 3 coverage gap(s)") and len(err) == 4
    assert sorted(os.listdir(tmp_path)) == before  # no model, report, plots or temporary file
    assert main([str(model), "--explain", "--strict"]) == 3  # the structural check needs no compile
    assert len([l for l in _lines(capfd.readouterr().err) if "note: coverage" in l]) == 3


def test_a_clean_model_compiles_with_only_the_summary(paths, tmp_path, capfd):
    model, buf = paths()
    out, report = tmp_path / "o.onnx", tmp_path / "r.json"
    assert main([str(model), "--calib", str(buf), "-o", str(out), "--report", str(report), "--strict"]) == 0
    captured = capfd.readouterr()
    assert captured.err == ""  # nothing from ONNX Runtime's log either
    assert "qvla-compile: 6 of 7 linears quantized (w4a8, llm+dit-mlp; 1 other: 1 llm); " in captured.out
    assert json.loads(report.read_text())["coverage"] == {"ok": True, "gaps": [], "roles_other": 1,
                                                          "roles_other_by_region": {"llm": 1}, "subgraph_linears": 0}
    assert out.exists()


def test_the_python_api_reports_the_coverage():
    from qvla_compiler import QuantConfig, compile_model

    report = compile_model(block_model(act="Sin"), None, QuantConfig(bits="w4a16")).report
    assert not report["coverage"]["ok"] and [g["linears"] for g in report["coverage"]["gaps"]] == [[], ["fc1"], ["fc2"]]
    assert compile_model(block_model(), None, QuantConfig(bits="w4a16")).report["coverage"]["ok"]
