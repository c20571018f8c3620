"""bench/floor.py: the floor arithmetic on a synthetic profile (floor = others + sum t_i x r_i), the
attribution of fused and bias nodes to their linears, and the parsing of a real ORT profile of a
graph built here."""

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto as T
from onnx import helper as h
from onnx import numpy_helper

from bench import floor
from qvla_compiler.core.kernel_choice import KernelTable


def _layer(node, k, n, bits=None, weight_only=False, block=0):
    return {"node": node, "name": node, "in_features": k, "out_features": n, "weight_only": weight_only,
            "quantized": bits is not None and not weight_only, "bits": bits, "weight_block": block if bits else None}


def _node(op, us, shape=None):
    return {"op": op, "us": us, "shape": shape}


def _table():
    ratios = {"int4_cast": (0.5, 0.4, 0.6), "qdq_matmul_nbits": (0.9, 0.8, 1.0), "qdq_float": (1.05, 1.0, 1.1),
              "matmul_nbits": (0.7, 0.6, 0.8)}
    cell = {"M": 8, "K": 256, "N": 256, "bits": 4,
            "ratios": {k: {"ratio": r, "range": [lo, hi]} for k, (r, lo, hi) in ratios.items()}}
    return KernelTable("test", "test", (cell,))


def test_floor_is_the_others_plus_each_linear_at_its_best_ratio():
    # two linears: mm1 quantized (its MatMul and bias Add), mm2 kept float (ORT's fused Gemm)
    nodes = {"mm1": _node("MatMul", 100.0, [1, 8, 256]), "add1": _node("Add", 10.0, [1, 8, 256]),
             "mm2/MatMulAddFusion": _node("Gemm", 50.0, [8, 256]), "relu": _node("Relu", 20.0),
             "reshape": _node("Reshape", 5.0)}
    layers = [_layer("mm1", 256, 256, "w4a8"), _layer("mm2", 256, 256)]
    mine, others, missing = floor.attribute(nodes, layers, {"mm1": "add1"}, {})
    assert mine["mm1"]["us"] == 110.0 and mine["mm1"]["m"] == 8 and sorted(mine["mm1"]["nodes"]) == ["add1", "mm1"]
    assert mine["mm2"]["us"] == 50.0 and mine["mm2"]["m"] == 8 and dict(mine["mm2"]["by_op"]) == {"Gemm": 50.0}
    assert others == {"Relu": 20.0, "Reshape": 5.0} and missing == {}
    best = [floor.best_ratio(l, mine[l["node"]]["m"], _table()) for l in layers]
    assert [(b["form"], b["ratio"]) for b in best] == [("int4_cast", 0.5), ("float (layout)", 1.0)]
    assert best[0]["cell"] == "8x256x256"
    total = sum(v["us"] for v in nodes.values())
    terms = [(mine[l["node"]]["us"], b["ratio"], *b["range"]) for l, b in zip(layers, best)]
    got = floor.floor_of(total, terms)
    assert got["floor_us"] == pytest.approx(25.0 + 110.0 * 0.5 + 50.0 * 1.0)  # others + sum t_i x r_i
    assert got["floor_ratio"] == pytest.approx(130.0 / 185.0, abs=1e-4)
    assert got["floor_lo"] == pytest.approx((25 + 110 * 0.4 + 50) / 185, abs=1e-4)
    assert got["floor_hi"] == pytest.approx((25 + 110 * 0.6 + 50) / 185, abs=1e-4)


def test_best_ratio_takes_the_least_of_the_forms_the_bits_allow():
    table = _table()
    assert floor.best_ratio(_layer("a", 256, 256, "w4a16", weight_only=True), 8, table)["form"] == "matmul_nbits"
    blocked = floor.best_ratio(_layer("b", 256, 256, "w4a8", block=32), 8, table)  # MatMulNBits on the float input
    assert (blocked["form"], blocked["ratio"]) == ("matmul_nbits", 0.7)
    assert floor.best_ratio(_layer("c", 256, 256, "w8a8"), 8, table)["form"].startswith("unknown")  # no W8 cell
    assert floor.best_ratio(_layer("d", 256, 256, "w4a8"), None, table)["ratio"] == 1.0  # rows unknown


def test_a_node_of_two_linears_is_split_by_their_sizes_and_the_absent_are_said():
    nodes = {"q/packed": _node("MatMul", 90.0, [1, 8, 64]), "x": _node("Mul", 1.0)}
    layers = [_layer("q", 64, 64), _layer("q", 64, 128), _layer("gone", 64, 64), _layer("folded", 64, 64)]
    layers[1]["node"] = "q"  # two linears under one name prefix (e.g. packed q/k/v)
    mine, _, missing = floor.attribute(nodes, layers, {}, {"folded": "constant-folded by ORT"})
    assert mine["q"]["us"] == pytest.approx(90.0)  # 30 + 60, both entries keyed by the node name
    assert missing == {"gone": "fused into a node not named after it", "folded": "constant-folded by ORT"}


def _graph(path):
    """x [1, 4, 16] -> MatMul(W) 'mm' -> Add(b) 'bias' -> Tanh 't' and y [1, 16] -> MatMul 'mm2' ->
    Add 'bias2': ORT fuses each linear into a Gemm named after its MatMul (the 3-D one between two
    Reshapes of its own naming)."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal(s).astype(np.float32), n)
             for n, s in (("W", (16, 8)), ("b", (8,)), ("W2", (16, 8)), ("b2", (8,)))]
    nodes = [h.make_node("MatMul", ["x", "W"], ["xw"], name="mm"), h.make_node("Add", ["xw", "b"], ["xb"], name="bias"),
             h.make_node("Tanh", ["xb"], ["out"], name="t"), h.make_node("MatMul", ["y", "W2"], ["yw"], name="mm2"),
             h.make_node("Add", ["yw", "b2"], ["out2"], name="bias2")]
    value = lambda name, shape: h.make_tensor_value_info(name, T.FLOAT, shape)  # noqa: E731
    g = h.make_graph(nodes, "g", [value("x", [1, 4, 16]), value("y", [1, 16])],
                     [value("out", [1, 4, 8]), value("out2", [1, 8])], inits)
    onnx.save(h.make_model(g, opset_imports=[h.make_opsetid("", 17)]), str(path))
    return {n: rng.standard_normal(shape).astype(np.float32) for n, shape in (("x", (1, 4, 16)), ("y", (1, 16)))}


def test_a_real_ort_profile_parses_into_calls_nodes_and_linears(tmp_path):
    path = tmp_path / "g.onnx"
    feed = _graph(path)
    calls = floor.profile(path, feed, 1, 3)
    assert len(calls) == 3 and all(c["run_us"] > 0 for c in calls)
    nodes = floor.median_profile(calls)
    fused = {n.split("/")[0]: n for n in nodes if "/" in n}  # ORT's MatMulAddFusion, named after the MatMul
    assert set(fused) == {"mm", "mm2"} and {nodes[n]["op"] for n in fused.values()} == {"Gemm"}
    assert nodes[fused["mm"]]["shape"] == [4, 16] and nodes["t"]["op"] == "Tanh" and "bias" not in nodes
    layers = [_layer("mm", 16, 8, "w4a8"), _layer("mm2", 16, 8)]
    bias, why = floor.graph_facts(path, {"mm", "mm2"})
    assert bias == {"mm": "bias", "mm2": "bias2"} and why == {}
    mine, others, missing = floor.attribute(nodes, layers, bias, why)
    assert mine["mm"]["nodes"] == [fused["mm"]] and mine["mm"]["m"] == 4
    assert mine["mm2"]["nodes"] == [fused["mm2"]] and mine["mm2"]["m"] == 1
    assert set(others) <= {"Tanh", "Reshape"} and "Tanh" in others and missing == {}
    attributed = sum(others.values()) + sum(x["us"] for x in mine.values())
    assert sum(v["us"] for v in nodes.values()) == pytest.approx(attributed)


def test_the_command_writes_json_and_markdown(tmp_path):
    path = tmp_path / "g.onnx"
    feed = _graph(path)
    np.savez(tmp_path / "feeds.npz", **feed)
    report = {"config": {"layout": "test", "cpu": "generic"},
              "layers": [_layer("mm", 16, 8, "w4a8"), _layer("mm2", 16, 8)]}
    (tmp_path / "r.json").write_text(json.dumps(report))
    floor.main([str(path), "--report", str(tmp_path / "r.json"), "--compiled", str(path), "--threads", "1",
                "--feeds", str(tmp_path / "feeds.npz"), "--calls", "2", "--runs", "1", "--rounds", "2",
                "--out", str(tmp_path)])
    res = json.loads((tmp_path / "floor_r_vnni.json").read_text())
    row = res["threads"]["1"]
    assert 0 < row["floor_ratio"] <= 1 and row["achieved"]["ratio"] > 0 and row["linears"][0]["M"] == 4
    assert row["bias_in_other_nodes"] == [] and row["not_profiled"] == {}  # each bias is in its linear's Gemm
    assert "| 1 |" in (tmp_path / "floor_r_vnni.md").read_text()
