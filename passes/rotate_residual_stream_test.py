from collections import Counter

import numpy as np
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.core.rotation import block_diagonal_rotation
from qvla_compiler.passes.rotate_residual_stream import CannotRotate, RotateResidualStreamPass, plan_residual_rotation
from ir_testing import rel_err, run_ort

C = 16


def _stream_model(layer_norm: bool = False):
    """ids -> embedding -> h1 = h0 + fc2(gelu(fc1(rmsnorm(h0)))) -> out = head(rmsnorm(h1))."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal((11, C)).astype(np.float32), "table"),
             numpy_helper.from_array(np.array(2.0, np.float32), "two"),
             numpy_helper.from_array(np.array([-1], np.int64), "last"),
             numpy_helper.from_array(np.array(1e-6, np.float32), "eps")]
    nodes = [helper.make_node("Gather", ["table", "ids"], ["h0"])]

    def norm(x, tag):
        g = f"g_{tag}"
        inits.append(numpy_helper.from_array((1 + 0.2 * rng.standard_normal(C)).astype(np.float32), g))
        if layer_norm:
            nodes.append(helper.make_node("LayerNormalization", [x, g], [f"n_{tag}"], axis=-1))
            return f"n_{tag}"
        nodes.extend([helper.make_node("Pow", [x, "two"], [f"sq_{tag}"]),
                      helper.make_node("ReduceMean", [f"sq_{tag}", "last"], [f"ms_{tag}"]),
                      helper.make_node("Add", [f"ms_{tag}", "eps"], [f"mse_{tag}"]),
                      helper.make_node("Sqrt", [f"mse_{tag}"], [f"rms_{tag}"]),
                      helper.make_node("Reciprocal", [f"rms_{tag}"], [f"inv_{tag}"]),
                      helper.make_node("Mul", [x, f"inv_{tag}"], [f"nn_{tag}"]),
                      helper.make_node("Mul", [f"nn_{tag}", g], [f"n_{tag}"])])
        return f"n_{tag}"

    def linear(x, name, k, n):
        inits.append(numpy_helper.from_array((rng.standard_normal((k, n)) / np.sqrt(k)).astype(np.float32), f"W_{name}"))
        inits.append(numpy_helper.from_array((0.1 * rng.standard_normal(n)).astype(np.float32), f"b_{name}"))
        nodes.extend([helper.make_node("MatMul", [x, f"W_{name}"], [f"mm_{name}"], name=name),
                      helper.make_node("Add", [f"mm_{name}", f"b_{name}"], [f"y_{name}"])])
        return f"y_{name}"

    up = linear(norm("h0", "a"), "fc1", C, 32)
    nodes.append(helper.make_node("Gelu", [up], ["act"], domain="com.microsoft"))
    nodes.append(helper.make_node("Add", ["h0", linear("act", "fc2", 32, C)], ["h1"]))
    out = linear(norm("h1", "b"), "head", C, 3)
    nodes.append(helper.make_node("Identity", [out], ["out"]))
    graph = helper.make_graph(nodes, "stream", [helper.make_tensor_value_info("ids", TensorProto.INT64, ["B", 5])],
                              [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["B", 5, 3])], inits)
    opsets = [helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)]
    return ir.from_proto(helper.make_model(graph, opset_imports=opsets, ir_version=10))


def _layers(model):
    from ir_testing import linear_layer

    return [linear_layer(model, name) for name in ("fc1", "fc2", "head")]


def test_rotation_folds_into_every_linear_around_the_stream_and_is_exact():
    model = _stream_model()
    ids = np.random.default_rng(1).integers(0, 11, (2, 5)).astype(np.int64)
    y0 = run_ort(model, {"ids": ids})[0]
    h0 = next(v for n in model.graph for v in n.outputs if v.name == "h0")
    plan = plan_residual_rotation(h0, _layers(model), C)
    assert sorted(l.name for l in plan.writers) == ["fc2"]
    assert sorted(l.name for l, _ in plan.readers) == ["fc1", "head"]
    assert len(plan.tables) == 1 and len(plan.gammas) == 2
    ops = Counter(n.op_type for n in model.graph)
    RotateResidualStreamPass(plan, block_diagonal_rotation(C, C))(model)
    assert Counter(n.op_type for n in model.graph) == ops
    assert rel_err(run_ort(model, {"ids": ids})[0], y0) < 1e-5
    assert np.all(model.graph.initializers["g_a"].const_value.numpy() == 1)


def test_layer_norm_stream_is_refused():
    model = _stream_model(layer_norm=True)
    h0 = next(v for n in model.graph for v in n.outputs if v.name == "h0")
    with pytest.raises(CannotRotate):
        plan_residual_rotation(h0, _layers(model), C)
