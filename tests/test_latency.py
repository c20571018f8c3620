"""Latency apart from the closed loop (runtime/latency.py) and the demo's latency block."""

import numpy as np
import onnx_ir as ir
import pytest

from qvla_compiler.models.demo import print_latency
from qvla_compiler.runtime.latency import INT8_FLAGS, cpu_int8_features, interleaved_latency
from ir_testing import linear_graph


def _models(tmp_path):
    paths = {}
    for name, n in (("small", 16), ("large", 256)):
        model, _ = linear_graph(k=256, n=n)
        paths[name] = tmp_path / f"{name}.onnx"
        ir.save(model, paths[name])
    return paths


def test_interleaved_latency_reports_every_model_against_the_first(tmp_path):
    rows = interleaved_latency(_models(tmp_path), {"x": np.ones((4, 8, 256), np.float32)}, rounds=5)
    assert list(rows) == ["small", "large"] and rows["small"]["ratio"] == 1.0
    for r in rows.values():
        assert 0 < r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]


def test_one_model_times_in_onnx_runtime_and_in_openvino(tmp_path):
    """The peer runtime in the same interleaved run: (path, "openvino") beside plain paths."""
    pytest.importorskip("openvino")
    paths = _models(tmp_path)
    rows = interleaved_latency({"ort": paths["large"], "ov": (paths["large"], "openvino")},
                               {"x": np.ones((4, 8, 256), np.float32)}, rounds=3)
    assert list(rows) == ["ort", "ov"] and all(r["median_ms"] > 0 for r in rows.values())
    with pytest.raises(ValueError, match="runtime must be"):
        interleaved_latency({"x": (paths["large"], "tvm")}, {"x": np.ones((4, 8, 256), np.float32)})


def test_cpu_features_name_every_int8_flag():
    features = cpu_int8_features()
    assert set(INT8_FLAGS) <= set(features) and all(isinstance(features[f], bool) for f in INT8_FLAGS)


def test_demo_prints_latency_with_the_cpu_features(tmp_path, capsys):
    buffer = tmp_path / "calib.npz"
    np.savez(buffer, x=np.ones((3, 8, 256), np.float32))
    out = print_latency(_models(tmp_path), buffer, rounds=3)
    text = capsys.readouterr().out
    assert "int8 dot product" in text and "small" in text and "(x1.00)" in text
    assert set(out) == {1, 2}
