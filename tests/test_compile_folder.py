"""qvla-compile of an export folder (qvla_compiler/compile_folder.py): every graph its contract names,
each with the buffer beside --calib, OUT/contract.json last; no LeRobot needed (two tiny VLA exports
stand in for a prefix and a denoise graph)."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import onnxruntime as ort
import pytest
import tiny_vla

from qvla_compiler.cli import main
from qvla_compiler.runtime.lerobot_contract import CONTRACT, CONTRACT_FORMAT


@pytest.fixture()
def export(tmp_path, pi0_dynamo_onnx, gr00t_dynamo_onnx):
    folder = tmp_path / "out"
    folder.mkdir()
    graphs = {"prefix": pi0_dynamo_onnx, "denoise": gr00t_dynamo_onnx}
    for name, source in graphs.items():
        shutil.copy(source, folder / f"{name}.onnx")
        np.savez(tmp_path / f"calib.{name}.npz", **tiny_vla.make_inputs(source, batch=4, seed=1))
    contract = {"format": CONTRACT_FORMAT, "policy": {"type": "test"},
                "graphs": {name: {"file": f"{name}.onnx", "inputs": [], "outputs": []} for name in graphs}}
    (folder / CONTRACT).write_text(json.dumps(contract))
    return folder


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_every_graph_is_compiled_and_the_contract_written_last(export, tmp_path, capsys):
    before = _digest(export)
    out = tmp_path / "w4a8"
    assert main([str(export), "--calib", str(tmp_path / "calib.npz"), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.index("qvla-compile: prefix:") < printed.index("qvla-compile: denoise:") < printed.index(CONTRACT)
    contract = json.loads((out / CONTRACT).read_text())
    assert contract["compiled"]["bits"] == "w4a8" and contract["graphs"]["denoise"]["file"] == "denoise.onnx"
    for name in ("prefix", "denoise"):
        report = json.loads((out / f"{name}.report.json").read_text())
        assert report["census"]["on_integer_kernel"] == report["census"]["selected"] > 0
        ort.InferenceSession(str(out / f"{name}.onnx"), providers=["CPUExecutionProvider"])
    assert _digest(export) == before  # the export folder is never touched


def test_bad_input_exits_2_before_any_work_and_leaves_nothing(export, tmp_path, capsys):
    def one_line(argv):
        code = main(argv)
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1, err
        return err

    calib = str(tmp_path / "calib.npz")
    assert "calibration buffer" in one_line([str(export), "--calib", str(tmp_path / "no.npz"), "-o", str(tmp_path / "a")])
    assert "the export folder itself" in one_line([str(export), "--calib", calib, "-o", str(export)])
    assert "--plot is for one graph" in one_line([str(export), "--calib", calib, "-o", str(tmp_path / "b"),
                                                  "--plot", str(tmp_path / "plots")])
    assert "no contract.json" in one_line([str(tmp_path), "--calib", calib, "-o", str(tmp_path / "c")])
    assert "--calib names the buffer" in one_line([str(export), "-o", str(tmp_path / "d")])
    assert not any((tmp_path / n).exists() for n in "abcd")


def test_a_graph_that_fails_takes_the_graphs_compiled_before_it_along(export, tmp_path, capsys):
    (tmp_path / "calib.denoise.npz").write_bytes(b"not an npz")
    out = tmp_path / "half"
    assert main([str(export), "--calib", str(tmp_path / "calib.npz"), "-o", str(out)]) == 2
    assert "calib.denoise.npz" in capsys.readouterr().err
    assert not out.exists()
    # into an existing folder: the files this command wrote go, the folder and what it held stay
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main([str(export), "--calib", str(tmp_path / "calib.npz"), "-o", str(out)]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
