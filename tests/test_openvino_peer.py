"""bench/openvino_peer.py on a tiny policy-shaped graph: bench/nncf_baseline.py's NNCF recipe quantizes it,
and the timing (bench/timing.py's protocol) / held-out error loop runs every model in ORT and OpenVINO
(default and f32)."""

from __future__ import annotations

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper, save

pytest.importorskip("openvino")
pytest.importorskip("nncf")

from bench.baselines import weight_accounting  # noqa: E402
from bench.nncf_baseline import nncf_int8  # noqa: E402
from bench.openvino_peer import RUNTIMES, fastest, measure  # noqa: E402


def tiny_policy(path) -> None:
    """actions = relu(noise W1 + state Ws + mean(image) + mean(tokens)) W2: the policy I/O contract."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal(s).astype(np.float32) * 0.3, n)
             for n, s in (("w1", (4, 64)), ("ws", (8, 64)), ("w2", (64, 4)))]
    inits.append(numpy_helper.from_array(np.array([1], np.int64), "one"))
    nodes = [helper.make_node("MatMul", ["noise", "w1"], ["h"]),
             helper.make_node("MatMul", ["state", "ws"], ["s"]),
             helper.make_node("Unsqueeze", ["s", "one"], ["s3"]),
             helper.make_node("ReduceMean", ["image"], ["im"], keepdims=0),
             helper.make_node("Cast", ["tokens"], ["tf"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["tf"], ["tm"], keepdims=0),
             helper.make_node("Add", ["h", "s3"], ["a"]), helper.make_node("Add", ["a", "im"], ["b"]),
             helper.make_node("Add", ["b", "tm"], ["c"]), helper.make_node("Relu", ["c"], ["r"]),
             helper.make_node("MatMul", ["r", "w2"], ["actions"])]
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, 64, 64]),
              helper.make_tensor_value_info("tokens", TensorProto.INT64, ["batch", 20]),
              helper.make_tensor_value_info("state", TensorProto.FLOAT, ["batch", 8]),
              helper.make_tensor_value_info("noise", TensorProto.FLOAT, ["batch", 8, 4])]
    graph = helper.make_graph(nodes, "tiny_policy", inputs,
                              [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["batch", 8, 4])], inits)
    save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))


def feeds(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"image": rng.random((n, 3, 64, 64), np.float32), "tokens": rng.integers(0, 50, (n, 20)),
            "state": rng.standard_normal((n, 8)).astype(np.float32),
            "noise": rng.standard_normal((n, 8, 4)).astype(np.float32)}


def test_nncf_recipe_and_timing_loop(tmp_path):
    fp32, quantized = tmp_path / "tiny.onnx", tmp_path / "tiny.nncf.onnx"
    tiny_policy(fp32)
    np.savez(tmp_path / "calib.npz", **feeds(16, 0))
    settings = nncf_int8(fp32, tmp_path / "calib.npz", quantized)
    assert settings["subset_size"] == 16 and settings["model_type"] == "TRANSFORMER"
    assert weight_accounting(quantized)["quantized_weights"] >= 2  # int8 weights behind DequantizeLinear

    cfgs = {"fp32": {"path": str(fp32)}, "nncf-int8": {"path": str(quantized)}}
    latency, error, info, record = measure(cfgs, feeds(4, 1), threads=[1], rounds=2)
    keys = {f"{m}/{rt}" for m in cfgs for rt in RUNTIMES}
    assert set(latency[1]) == set(error) == set(info) == keys, info
    assert latency[1]["fp32/ort"]["x_ort_fp32"] == 1.0 and latency[1]["fp32/ort"]["interval"] == [1.0, 1.0]
    # bench/timing.py's protocol: 3 runs of fresh sessions, every session in each, the rounds kept
    assert record["protocol"]["runs"] == 3 and len(record["rounds_ms"]["1"]) == 3
    assert all(set(run["rounds_ms"]) == keys and len(run["rounds_ms"]["nncf-int8/ov"]) == 2 for run in record["rounds_ms"]["1"])
    row = latency[1]["nncf-int8/ov"]
    assert row["runs"] == 3 and row["interval"][0] <= row["x_ort_fp32"] <= row["interval"][1]
    assert error["fp32/ov-f32"]["relative"] < 1e-5  # the same float graph in both runtimes
    assert 0 < error["nncf-int8/ort"]["relative"] < 0.1  # int8 rounding, not another computation
    assert info["fp32/ov"]["inference_precision_hint"] in ("f32", "bf16", "f16")
    best = fastest(latency, cfgs)
    assert set(best[1]) == set(cfgs) and "interval" in best[1]["nncf-int8"]
