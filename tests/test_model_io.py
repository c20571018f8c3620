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
