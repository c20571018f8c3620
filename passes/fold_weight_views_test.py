import numpy as np
import onnx_ir as ir

from qvla_compiler.passes.find_layer_roles import _as_linear
from qvla_compiler.passes.fold_weight_views import FoldWeightViews
from ir_testing import check_model, op_types, rel_err, run_ort

E = 8


def _graph():
    """torch's MultiheadAttention cross-attention projections: W_q, W_kv = Split(in_proj_weight),
    b_q, b_kv = Split(in_proj_bias); q = x W_q^T + b_q, kv = m W_kv^T + b_kv."""
    rng = np.random.default_rng(0)
    x = ir.Value(name="x", shape=ir.Shape([2, 3, E]), type=ir.TensorType(ir.DataType.FLOAT))
    m = ir.Value(name="m", shape=ir.Shape([2, 5, E]), type=ir.TensorType(ir.DataType.FLOAT))
    graph = ir.Graph([x, m], [], nodes=[], opset_imports={"": 18}, name="g")

    def const(name, array):
        tensor = ir.tensor(np.asarray(array), name=name)
        value = ir.Value(name=name, shape=tensor.shape, type=ir.TensorType(tensor.dtype), const_value=tensor)
        graph.register_initializer(value)
        return value

    w, b = const("in_proj_weight", rng.standard_normal((3 * E, E)).astype(np.float32)), const("in_proj_bias", rng.standard_normal(3 * E).astype(np.float32))
    sizes = const("sizes", np.array([E, 2 * E], np.int64))
    w_split = ir.node("Split", [w, sizes], {"axis": 0}, num_outputs=2)
    b_split = ir.node("Split", [b, sizes], {"axis": 0}, num_outputs=2)
    nodes = [w_split, b_split]
    outs = []
    for src, part in ((x, 0), (m, 1)):
        t = ir.node("Transpose", [w_split.outputs[part]], {"perm": [1, 0]})
        mm = ir.node("MatMul", [src, t.outputs[0]], name=f"proj{part}")
        add = ir.node("Add", [mm.outputs[0], b_split.outputs[part]])
        nodes += [t, mm, add]
        outs.append(add.outputs[0])
    act = ir.node("Split", [x], {"axis": 2, "num_outputs": 2}, num_outputs=2)  # a split of an activation: not a weight
    nodes.append(act)
    for node in nodes:
        graph.append(node)
    graph.outputs.extend([*outs, *act.outputs])
    for value, shape in zip(graph.outputs, ([2, 3, E], [2, 5, 2 * E], [2, 3, E // 2], [2, 3, E // 2])):
        value.type, value.shape = ir.TensorType(ir.DataType.FLOAT), ir.Shape(shape)
    return ir.Model(graph, ir_version=10)


def test_split_weight_and_bias_become_one_constant_per_part_exactly():
    model = _graph()
    feeds = {"x": np.random.default_rng(1).standard_normal((2, 3, E)).astype(np.float32),
             "m": np.random.default_rng(2).standard_normal((2, 5, E)).astype(np.float32)}
    ref = run_ort(model, feeds)
    assert [n.op_type for n in model.graph].count("Split") == 3
    assert FoldWeightViews()(model).modified
    assert op_types(model) == sorted(["Transpose", "MatMul", "Add"] * 2 + ["Split"])  # the activation's Split stays
    check_model(model)
    assert all(rel_err(a, b) < 1e-6 for a, b in zip(run_ort(model, feeds), ref))
    parts = [model.graph.initializers[n].const_value.shape for n in ("in_proj_weight.split0", "in_proj_weight.split1")]
    assert [tuple(p) for p in parts] == [(E, E), (2 * E, E)]
    # both projections are now linears of a constant weight, with their biases
    layers = {l.node.name: l for l in _linears(model)}
    assert set(layers) == {"proj0", "proj1"} and all(l.bias is not None for l in layers.values())
    assert not FoldWeightViews()(model).modified


def _linears(model):
    return [layer for n in model.graph if (layer := _as_linear(n, n.name)) is not None]


def test_a_split_that_feeds_no_linear_is_not_folded():
    x = ir.Value(name="x", shape=ir.Shape([2, E]), type=ir.TensorType(ir.DataType.FLOAT))
    graph = ir.Graph([x], [], nodes=[], opset_imports={"": 18})
    table = ir.Value(name="table", const_value=ir.tensor(np.ones((4, E), np.float32), name="table"))
    graph.register_initializer(table)
    split = ir.node("Split", [table], {"axis": 0, "num_outputs": 2}, num_outputs=2)
    add = ir.node("Add", [x, split.outputs[0]])
    graph.append(split), graph.append(add)
    graph.outputs.append(add.outputs[0])
    model = ir.Model(graph, ir_version=10)
    assert not FoldWeightViews()(model).modified and op_types(model) == ["Add", "Split"]
