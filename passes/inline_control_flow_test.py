import numpy as np
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir import graph as g
from qvla_compiler.passes.inline_control_flow import InlineControlFlow
from ir_testing import check_model, op_types, rel_err, run_ort

C = 8
_RNG = np.random.default_rng(0)
W1, W2 = ((_RNG.standard_normal((C, C)) / np.sqrt(C)).astype(np.float32) for _ in range(2))


def _f(name: str, shape) -> helper.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def _model(nodes, inputs, outputs, inits=()) -> ir.Model:
    graph = helper.make_graph(nodes, "cf", inputs, outputs, [numpy_helper.from_array(W1, "W1"), *inits])
    return ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10))


def _loop_model(trip_count_input: bool = False, linears: bool = True) -> ir.Model:
    """x (B, C) -> Loop 'denoise' x = x + 0.25 * tanh(x W1) W2, 3 times; W1 outer, W2 the body's own."""
    f = ["MatMul", "Tanh", "MatMul"] if linears else ["Tanh", "Sin", "Cos"]
    body = helper.make_graph(
        [helper.make_node("Identity", ["cond_in"], ["cond_out"]),
         helper.make_node(f[0], ["x_in", "W1"] if linears else ["x_in"], ["h"], name="fc1"),
         helper.make_node(f[1], ["h"], ["a"]),
         helper.make_node(f[2], ["a", "W2"] if linears else ["a"], ["v"], name="fc2"),
         helper.make_node("Constant", [], ["dt"], value=numpy_helper.from_array(np.array(0.25, np.float32))),
         helper.make_node("Mul", ["v", "dt"], ["dv"]),
         helper.make_node("Add", ["x_in", "dv"], ["x_out"])],
        "body", [helper.make_tensor_value_info("i", TensorProto.INT64, []), helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
                 _f("x_in", ["B", C])],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []), _f("x_out", ["B", C])],
        [numpy_helper.from_array(W2, "W2")])
    inits = [numpy_helper.from_array(np.array(True), "true")]
    inputs = [_f("x", ["B", C])]
    if trip_count_input:
        inputs.append(helper.make_tensor_value_info("n", TensorProto.INT64, []))
    else:
        inits.append(numpy_helper.from_array(np.array(3, np.int64), "n"))
    loop = helper.make_node("Loop", ["n", "true", "x"], ["y"], name="denoise", body=body)
    return _model([loop], inputs, [_f("y", ["B", C])], inits)


def _inlined(model: ir.Model, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Run the pass, check the result against the original in ORT and with onnx.checker."""
    ref = run_ort(model, feeds)
    assert InlineControlFlow()(model).modified
    check_model(model)
    out = run_ort(model, feeds)
    for a, b in zip(out, ref, strict=True):
        assert a.shape == b.shape and rel_err(a, b) < 1e-5
    return out


def test_loop_with_a_constant_trip_count_is_unrolled_exactly():
    model = _loop_model()
    x = _RNG.standard_normal((2, C)).astype(np.float32)
    _inlined(model, {"x": x})
    assert op_types(model) == sorted(["Constant", "MatMul", "Tanh", "MatMul", "Mul", "Add"] * 3)
    weights = {n.inputs[1].name for n in model.graph if n.op_type == "MatMul"}
    assert len(weights) == 2 and "W1" in weights  # the outer weight and one hoisted copy of the body's: one group each
    chain = g.euler_chain(model.graph)  # x_0 = x, x_1, x_2, x_3 = y: the dt of every step is a scalar constant
    assert [v.name for v in (chain[0], chain[-1])] == ["x", "y"] and len(chain) == 4


def test_scan_is_unrolled_with_reversed_input_and_stacked_output():
    body = helper.make_graph(
        [helper.make_node("MatMul", ["x_t", "W1"], ["h"], name="in_proj"),
         helper.make_node("Add", ["s_in", "h"], ["s_out"]),
         helper.make_node("MatMul", ["s_out", "W1"], ["y_t"], name="out_proj")],
        "body", [_f("s_in", ["B", C]), _f("x_t", ["B", C])], [_f("s_out", ["B", C]), _f("y_t", ["B", C])])
    scan = helper.make_node("Scan", ["s0", "xs"], ["s", "ys"], name="scan", body=body, num_scan_inputs=1,
                            scan_input_directions=[1], scan_output_axes=[1])
    model = _model([scan], [_f("s0", [2, C]), _f("xs", [4, 2, C])], [_f("s", [2, C]), _f("ys", [2, 4, C])])
    _inlined(model, {"s0": _RNG.standard_normal((2, C)).astype(np.float32),
                     "xs": _RNG.standard_normal((4, 2, C)).astype(np.float32)})
    assert op_types(model) == sorted(["Gather", "MatMul", "Add", "MatMul", "Unsqueeze"] * 4 + ["Concat"])


def test_if_with_a_constant_condition_inlines_the_taken_branch():
    branch = lambda name, w: helper.make_graph(  # noqa: E731
        [helper.make_node("MatMul", ["x", w], [f"{name}_y"], name=name)], name, [], [_f(f"{name}_y", ["B", C])])
    node = helper.make_node("If", ["flag"], ["y"], name="choose", then_branch=branch("then", "W1"), else_branch=branch("else", "W2"))
    model = _model([node], [_f("x", ["B", C])], [_f("y", ["B", C])],
                   [numpy_helper.from_array(np.array(False), "flag"), numpy_helper.from_array(W2, "W2")])
    _inlined(model, {"x": _RNG.standard_normal((3, C)).astype(np.float32)})
    assert op_types(model) == ["MatMul"]
    assert [n.inputs[1].name for n in model.graph] == ["W2"]


def test_loop_with_a_trip_count_computed_at_run_time_is_refused_naming_it():
    with pytest.raises(QvlaInputError) as info:
        InlineControlFlow()(_loop_model(trip_count_input=True))
    assert str(info.value) == ("Loop 'denoise' holds 2 linears in its body with a trip count computed at run time: qvla quantizes "
                               "linears of the main graph only; export the loop unrolled (a fixed number of steps) or with a "
                               "constant trip count")


def test_loop_without_linears_is_left_alone():
    model = _loop_model(linears=False)
    assert not InlineControlFlow()(model).modified
    assert op_types(model) == ["Loop"]


def test_if_on_the_iteration_number_inside_a_loop_folds_and_inlines_per_step():
    """for i in range(3): v = x W1 if i == 0 else x W2; x = x + (0.1 i) v; vs[i] = v (no cond input,
    cond passed through)."""
    branch = lambda name, w: helper.make_graph(  # noqa: E731
        [helper.make_node("MatMul", ["x_in", w], [f"{name}_y"], name=name)], name, [], [_f(f"{name}_y", ["B", C])])
    scalar = lambda name, array: helper.make_node("Constant", [], [name], value=numpy_helper.from_array(array))  # noqa: E731
    body = helper.make_graph(
        [scalar("zero", np.array(0, np.int64)), helper.make_node("Equal", ["i", "zero"], ["first"]),
         helper.make_node("If", ["first"], ["v"], name="pick", then_branch=branch("a", "W1"), else_branch=branch("b", "W2")),
         helper.make_node("Cast", ["i"], ["fi"], to=TensorProto.FLOAT), scalar("k", np.array(0.1, np.float32)),
         helper.make_node("Mul", ["fi", "k"], ["dt"]), helper.make_node("Mul", ["v", "dt"], ["dv"]),
         helper.make_node("Add", ["x_in", "dv"], ["x_out"])],
        "body", [helper.make_tensor_value_info("i", TensorProto.INT64, []), helper.make_tensor_value_info("c", TensorProto.BOOL, []),
                 _f("x_in", ["B", C])],
        [helper.make_tensor_value_info("c", TensorProto.BOOL, []), _f("x_out", ["B", C]), _f("v", ["B", C])])
    loop = helper.make_node("Loop", ["n", "", "x"], ["y", "vs"], name="loop", body=body)
    model = _model([loop], [_f("x", ["B", C])], [_f("y", ["B", C]), _f("vs", [3, "B", C])],
                   [numpy_helper.from_array(W2, "W2"), numpy_helper.from_array(np.array(3, np.int64), "n")])
    _inlined(model, {"x": _RNG.standard_normal((2, C)).astype(np.float32)})
    assert [n.inputs[1].name for n in model.graph if n.op_type == "MatMul"] == ["W1", "W2", "W2"]
    assert op_types(model) == sorted(["MatMul", "Mul", "Add", "Unsqueeze"] * 3 + ["Concat"])
