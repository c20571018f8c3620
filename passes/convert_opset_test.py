import numpy as np
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.passes import convert_opset
from qvla_compiler.passes.convert_opset import ConvertOpsetPass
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
    assert ConvertOpsetPass(21, buf)(model).modified
    assert model.opset_imports[""] == 21
    reduce = next(n for n in model.graph if n.op_type == "ReduceMean")
    assert "axes" not in reduce.attributes and len(reduce.inputs) == 2
    assert rel_err(run_ort(model, buf.arrays)[0], ref) < 1e-6


def test_no_buffer_checks_on_a_synthetic_feed():
    model = _rmsnorm_linear(18)
    assert ConvertOpsetPass(21)(model).modified and model.opset_imports[""] == 21
    assert not ConvertOpsetPass(21)(model).modified  # already there


def test_a_conversion_that_leaves_an_op_behind_is_one_line_naming_it(monkeypatch):
    class BumpOnly:  # what a converter without a ReduceMean adapter does
        def __init__(self, version, fallback):
            self.version = version

        def __call__(self, model):
            model.opset_imports[""] = self.version
            for node in model.graph:
                node.version = None

    monkeypatch.setattr(convert_opset, "ConvertVersionPass", BumpOnly)
    with pytest.raises(QvlaInputError, match="does not load in ONNX Runtime.*ReduceMean") as err:
        ConvertOpsetPass(21, _buffer())(_rmsnorm_linear(17))
    assert "\n" not in str(err.value)


def test_a_conversion_that_moves_the_outputs_is_refused(monkeypatch):
    real = convert_opset._run
    # the reference taken before converting is off by 1e-3: what a converter that changed the math gives
    monkeypatch.setattr(convert_opset, "_run", lambda model, feeds: [o * (1 + 1e-3) for o in real(model, feeds)])
    with pytest.raises(QvlaInputError, match=r"changed output y by 1.0e-03"):
        ConvertOpsetPass(21, _buffer())(_rmsnorm_linear(17))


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
    assert ConvertOpsetPass(21, buf)(model).modified and model.opset_imports[""] == 21
    assert rel_err(run_ort(model, buf.arrays)[0], ref) < 1e-6
    assert "Traceback" not in capfd.readouterr().err


def test_a_schemaless_op_beside_an_op_that_changed_converts_both():
    """Corpus class R5 (issue 18): ORT's optimized export at opset 17 has SimplifiedLayerNormalization
    (no ONNX schema) and a ReduceMean with an `axes` attribute. The C++ converter must adapt the
    ReduceMean while the unknown op crosses in a private domain and comes back as it was."""
    model = _rmsnorm_linear(17)
    gain = ir.Value(name="g4", shape=ir.Shape([4]), type=ir.TensorType(ir.DataType.FLOAT),
                    const_value=ir.tensor(np.linspace(0.5, 1.5, 4).astype(np.float32), name="g4"))
    model.graph.register_initializer(gain)
    y = model.graph.outputs[0]
    norm = ir.node("SimplifiedLayerNormalization", [y, gain], {"axis": -1, "epsilon": 1e-6}, name="sln")
    model.graph.append(norm)
    norm.outputs[0].name, norm.outputs[0].dtype, norm.outputs[0].shape = "z", ir.DataType.FLOAT, ir.Shape(["B", 3, 4])
    model.graph.outputs[0] = norm.outputs[0]
    buf = _buffer()
    ref = run_ort(model, buf.arrays)[0]
    assert ConvertOpsetPass(21, buf)(model).modified
    assert model.opset_imports == {"": 21}  # the private domain is gone
    ops = {n.op_type: n for n in model.graph}
    assert ops["SimplifiedLayerNormalization"].domain == "" and "axes" not in ops["ReduceMean"].attributes
    assert rel_err(run_ort(model, buf.arrays)[0], ref) < 1e-6


def test_external_data_constant_weights_convert_through_the_compile_order(tmp_path):
    """Corpus class R6 (issue 18): an opset-17 export whose weights are Constant nodes with their
    tensors in external data. The C++ converter serializes the graph and lost the folder of the
    data file ("model.onnx.data" not found); the compile lifts such constants to initializers
    first, which the conversion keeps by reference."""
    import onnx

    from qvla_compiler.core.config import QuantConfig
    from qvla_compiler.ir.results import OpsetConversion, Results
    from qvla_compiler.passes.convert_opset import ConvertOpset
    from qvla_compiler.pipeline import analysis_passes, compile_inputs

    proto = ir.serde.serialize_model(_rmsnorm_linear(17))
    w = next(t for t in proto.graph.initializer if t.name == "W")
    proto.graph.initializer.remove(w)
    w = numpy_helper.from_array(np.random.default_rng(2).standard_normal((8, 256)).astype(np.float32) @
                                np.random.default_rng(3).standard_normal((256, 4)).astype(np.float32) / 16, "W")
    proto.graph.node.insert(0, helper.make_node("Constant", [], ["W"], value=w))
    path = tmp_path / "model.onnx"
    onnx.save(proto, str(path), save_as_external_data=True, all_tensors_to_one_file=True, location="model.onnx.data",
              size_threshold=64, convert_attribute=True)
    model, buf = ir.load(str(path)), _buffer()
    assert any(n.op_type == "Constant" for n in model.graph)
    ref = run_ort(model, buf.arrays)[0]
    results = Results(compile_inputs(buf, QuantConfig(bits="w4a8")))
    for p in analysis_passes(results):  # the compile's passes up to the conversion
        p(model)
        if isinstance(p, ConvertOpset):
            break
    assert results[OpsetConversion].converted_from == 17 and model.opset_imports[""] == 21
    assert rel_err(run_ort(model, buf.arrays)[0], ref) < 1e-6


def test_conversion_to_opset_21_raises_an_older_ir_version_to_10():
    """INT4 tensors need IR 10: a legacy export at IR 8 must not stay there after the conversion."""
    from ir_testing import linear_graph

    model, _ = linear_graph(opset=18)
    model.ir_version = 8
    assert ConvertOpsetPass(21)(model).modified
    assert model.ir_version == 10
