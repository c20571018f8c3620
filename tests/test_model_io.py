"""qvla_compiler.core.model_io: what is saved stands on its own."""

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.core.model_io import load_model, save_model


def _linear(k=32, n=16) -> ir.Model:
    x = ir.Value(name="x", shape=ir.Shape(["B", k]), type=ir.TensorType(ir.DataType.FLOAT))
    w = ir.Value(name="W", shape=ir.Shape([k, n]), type=ir.TensorType(ir.DataType.FLOAT),
                 const_value=ir.tensor(np.random.default_rng(0).standard_normal((k, n)).astype(np.float32), name="W"))
    node = ir.node("MatMul", [x, w], name="mm")
    node.outputs[0].name, node.outputs[0].dtype, node.outputs[0].shape = "y", ir.DataType.FLOAT, ir.Shape(["B", n])
    graph = ir.Graph([x], [node.outputs[0]], nodes=[node], initializers=[w], opset_imports={"": 21})
    return ir.Model(graph, ir_version=10)


def test_inline_output_of_an_external_data_input_does_not_refer_to_the_input(tmp_path):
    (tmp_path / "in").mkdir()
    src = tmp_path / "in" / "m.onnx"
    ir.save(_linear(), src, external_data="m.onnx.data", size_threshold_bytes=0)
    out = tmp_path / "out" / "m.copy.onnx"
    save_model(load_model(src), out)
    assert sorted(p.name for p in out.parent.iterdir()) == ["m.copy.onnx"]
    proto = onnx.load(str(out), load_external_data=False)
    assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in proto.graph.initializer)
    x = np.ones((2, 32), np.float32)
    y = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    ref = ort.InferenceSession(str(src), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert np.array_equal(y, ref)


def test_external_data_is_seen_in_initializers_and_constant_nodes(tmp_path):
    """qvla-compile's default (--external-data as the input) reads this: weights in Constant nodes
    count too, as an opset-17 exporter writes them."""
    from onnx import TensorProto, helper, numpy_helper

    from qvla_compiler.core.model_io import has_external_data

    const = helper.make_node("Constant", [], ["W"], value=numpy_helper.from_array(np.ones((64, 64), np.float32), "W"))
    mm = helper.make_node("MatMul", ["x", "W"], ["y"])
    graph = helper.make_graph([const, mm], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 64])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 64])])
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.save_model(proto, str(tmp_path / "inline.onnx"))
    onnx.save_model(proto, str(tmp_path / "const.onnx"), save_as_external_data=True, size_threshold=0,
                    location="const.onnx.data", convert_attribute=True)
    (tmp_path / "init").mkdir()
    ir.save(_linear(), tmp_path / "init" / "m.onnx", external_data="m.onnx.data", size_threshold_bytes=0)
    assert not has_external_data(load_model(tmp_path / "inline.onnx"))
    assert has_external_data(load_model(tmp_path / "const.onnx"))
    assert has_external_data(load_model(tmp_path / "init" / "m.onnx"))
