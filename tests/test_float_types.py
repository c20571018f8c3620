"""float16 / bfloat16 models: type conversion, and ORT sessions on bfloat16 models (a float32 copy)."""

import ml_dtypes
import numpy as np
import onnx_ir as ir
import pytest

from qvla_compiler.core import probes
from qvla_compiler.core.float_types import (convert_float_type, float32_behind_casts, graph_float_types, has_float_type,
                                          linear_float_type)
from ir_testing import check_model, linear_graph, rel_err

F16, BF16, F32 = ir.DataType.FLOAT16, ir.DataType.BFLOAT16, ir.DataType.FLOAT
X = np.random.default_rng(0).standard_normal((2, 5, 64)).astype(np.float32)


@pytest.mark.parametrize("dtype", [F16, BF16])
def test_conversion_of_a_clone_leaves_the_original_alone(dtype):
    model, _ = linear_graph(opset=21)
    clone = model.clone()  # shares its type objects with the original
    assert convert_float_type(clone, F32, dtype) > 0
    assert graph_float_types(clone) == {dtype} and graph_float_types(model) == {F32}
    check_model(clone)
    back = clone.clone()
    convert_float_type(back, dtype, F32)
    assert graph_float_types(back) == {F32} and graph_float_types(clone) == {dtype}


def test_bfloat16_session_runs_an_exact_float32_copy_and_takes_bfloat16_feeds():
    model, _ = linear_graph(opset=21)
    reference = probes.make_session(model).run(None, {"x": X.astype(ml_dtypes.bfloat16).astype(np.float32)})[0]
    convert_float_type(model, F32, BF16)  # every weight rounded to bfloat16
    w = model.graph.initializers["W"].const_value.numpy().astype(np.float32)
    b = model.graph.initializers["b"].const_value.numpy().astype(np.float32)
    xb = X.astype(ml_dtypes.bfloat16)
    session = probes.make_session(model)  # ORT itself has no bfloat16 MatMul/Add on CPU
    for feed in (xb, xb.view(np.dtype("V2"))):  # as ml_dtypes, or as np.load returns a saved array
        y = session.run(None, {"x": feed})[0]
        assert y.dtype == np.float32
        assert rel_err(y, xb.astype(np.float32) @ w + b) < 1e-6
    assert rel_err(y, reference) < 2e-2  # bfloat16 weights vs float32 ones
    assert has_float_type(model, BF16) and graph_float_types(model) == {BF16}  # the model itself is unchanged


def test_probe_values_are_float32_for_float16_models():
    from qvla_compiler.core.calib_buffer import CalibrationBuffer

    model, _ = linear_graph(opset=21)
    convert_float_type(model, F32, F16)
    seen = []
    probes.run_with_probes(model, ["x", "y0"], CalibrationBuffer({"x": X.astype(np.float16)}), 2, seen.append)
    assert seen and all(v.dtype == np.float32 for batch in seen for v in batch.values())


def test_float32_behind_casts_keeps_the_interface_and_the_values():
    model, _ = linear_graph(opset=21)
    convert_float_type(model, F32, BF16)
    xb = X.astype(ml_dtypes.bfloat16)
    before = probes.make_session(model).run(None, {"x": xb})[0]
    renamed = {}
    assert float32_behind_casts(model, BF16, renamed) == 2
    assert renamed == {"y0": "y0_float32"}
    g = model.graph
    assert g.inputs[0].dtype == BF16 and g.outputs[0].dtype == BF16 and g.outputs[0].name == "y0"
    assert {n.op_type for n in g} == {"Cast", "MatMul", "Add"}
    assert all(v.const_value.dtype == F32 for v in g.initializers.values())
    check_model(model)
    after = probes.make_session(model).run(None, {"x": xb})[0]
    # the float32 copy of the original has float32 outputs, the converted model bfloat16 ones (read
    # back as float32 by the session hook): equal up to that last rounding
    assert rel_err(after, before) < 1e-2


def test_linear_float_type_follows_the_weight_through_a_cast():
    model, layers = linear_graph(opset=21)
    assert linear_float_type(layers[0].node) == F32
    g = model.graph
    w = g.initializers["W"]
    w16 = ir.Value(name="W16", shape=w.shape, type=ir.TensorType(F16),
                   const_value=ir.tensor(w.const_value.numpy().astype(np.float16), name="W16"))
    g.register_initializer(w16)
    cast = ir.node("Cast", [w16], {"to": F32}, name="W_cast")
    g.insert_before(layers[0].node, cast)
    layers[0].node.replace_input_with(1, cast.outputs[0])
    g.inputs[0].type = None  # nothing declared on x: the Cast on the weight's way decides
    assert linear_float_type(layers[0].node) == F32
    convert_float_type(model, F32, F16)
    assert linear_float_type(layers[0].node) == F16


def test_a_bfloat16_buffer_saved_by_numpy_reads_back_as_bfloat16(tmp_path):
    """np.savez stores bfloat16 as 2-byte records (|V2); the buffer reader views them as bfloat16."""
    import ml_dtypes
    import numpy as np
    import onnx_ir as ir

    from qvla_compiler.core.calib_buffer import load_calibration_buffer

    x = ir.Value(name="x", shape=ir.Shape(["B", 4]), type=ir.TensorType(ir.DataType.BFLOAT16))
    y = ir.node("Identity", [x], name="id")
    y.outputs[0].name, y.outputs[0].dtype, y.outputs[0].shape = "y", ir.DataType.BFLOAT16, ir.Shape(["B", 4])
    model = ir.Model(ir.Graph([x], y.outputs, nodes=[y], opset_imports={"": 21}), ir_version=10)
    data = (np.arange(8, dtype=np.float32).reshape(2, 4) / 4).astype(ml_dtypes.bfloat16)
    np.savez(tmp_path / "b.npz", x=data)
    buffer = load_calibration_buffer(tmp_path / "b.npz", model)
    assert buffer.arrays["x"].dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(buffer.arrays["x"].astype(np.float32), data.astype(np.float32))
