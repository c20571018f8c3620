import numpy as np
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir.context import CompileContext
from qvla_compiler.passes import convert_opset
from qvla_compiler.passes.convert_opset import ConvertOpset
from ir_testing import rel_err, run_ort


def _rmsnorm_linear(opset: int) -> ir.Model:
    """x * rsqrt(mean(x^2) + eps) @ W, ReduceMean's axes an attribute (opset 17, as TorchScript writes it)."""
    w = np.random.default_rng(0).standard_normal((8, 4)).astype(np.float32)
    nodes = [
        helper.make_node("Mul", ["x", "x"], ["sq"]),
        (helper.make_node("ReduceMean", ["sq"], ["ms"], axes=[-1], keepdims=1) if opset < 18
         else helper.make_node("ReduceMean", ["sq", "axes"], ["ms"], keepdims=1)),
        helper.make_node("Add", ["ms", "eps"], ["mse"]),
        helper.make_node("Sqrt", ["mse"], ["rms"]),
        helper.make_node("Div", ["x", "rms"], ["n"]),
        helper.make_node("MatMul", ["n", "W"], ["y"]),
    ]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 3, 4])],
                              [numpy_helper.from_array(w, "W"), numpy_helper.from_array(np.array(1e-6, np.float32), "eps"),
                               numpy_helper.from_array(np.array([-1], np.int64), "axes")])
    return ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], ir_version=8))


def _buffer():
    return CalibrationBuffer({"x": np.random.default_rng(1).standard_normal((4, 3, 8)).astype(np.float32)})


def test_opset_17_reduce_mean_axes_attribute_becomes_an_input_and_outputs_are_unchanged():
    model, buf = _rmsnorm_linear(17), _buffer()
    ref = run_ort(model, buf.arrays)[0]
    assert ConvertOpset(21, CompileContext(QuantConfig(), buf))(model).modified
    assert model.opset_imports[""] == 21
    reduce = next(n for n in model.graph if n.op_type == "ReduceMean")
    assert "axes" not in reduce.attributes and len(reduce.inputs) == 2
    assert rel_err(run_ort(model, buf.arrays)[0], ref) < 1e-6


def test_no_buffer_checks_on_a_synthetic_feed():
    model = _rmsnorm_linear(18)
    assert ConvertOpset(21)(model).modified and model.opset_imports[""] == 21
    assert not ConvertOpset(21)(model).modified  # already there


def test_a_conversion_that_leaves_an_op_behind_is_one_line_naming_it(monkeypatch):
    class BumpOnly:  # what a converter without a ReduceMean adapter does
        def __init__(self, version, fallback):
            self.version = version

        def __call__(self, model):
            model.opset_imports[""] = self.version
            for node in model.graph:
                node.version = None

    import onnxscript.version_converter

    monkeypatch.setattr(onnxscript.version_converter, "ConvertVersionPass", BumpOnly)
    with pytest.raises(QvlaInputError, match="does not load in ONNX Runtime.*ReduceMean") as err:
        ConvertOpset(21, CompileContext(QuantConfig(), _buffer()))(_rmsnorm_linear(17))
    assert "\n" not in str(err.value)


def test_a_conversion_that_moves_the_outputs_is_refused(monkeypatch):
    real = convert_opset._run
    # the reference taken before converting is off by 1e-3: what a converter that changed the math gives
    monkeypatch.setattr(convert_opset, "_run", lambda model, feeds: [o * (1 + 1e-3) for o in real(model, feeds)])
    with pytest.raises(QvlaInputError, match=r"changed output y by 1.0e-03"):
        ConvertOpset(21, CompileContext(QuantConfig(), _buffer()))(_rmsnorm_linear(17))


def test_an_op_the_cxx_converter_has_no_schema_for_is_carried_over(capfd):
    """ORT's optimizer writes SimplifiedLayerNormalization in the default domain; onnx's C++
    converter refuses the model, onnxscript's carries the op over, ORT checks the result; nothing
    is logged to the user."""
    w = np.random.default_rng(0).standard_normal((8, 4)).astype(np.float32)
    nodes = [helper.make_node("SimplifiedLayerNormalization", ["x", "g"], ["n"], axis=-1, epsilon=1e-6),
             helper.make_node("MatMul", ["n", "W"], ["y"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 3, 4])],
                              [numpy_helper.from_array(w, "W"), numpy_helper.from_array(np.ones(8, np.float32), "g")])
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8))
    buf = _buffer()
    ref = run_ort(model, buf.arrays)[0]
    assert ConvertOpset(21, CompileContext(QuantConfig(), buf))(model).modified and model.opset_imports[""] == 21
    assert rel_err(run_ort(model, buf.arrays)[0], ref) < 1e-6
    assert "Traceback" not in capfd.readouterr().err
