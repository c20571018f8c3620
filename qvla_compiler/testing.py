"""Helpers for the passes' tests: tiny hand-built linear graphs and running them in ORT."""

from __future__ import annotations

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.passes.find_layer_roles import LinearLayer
from qvla_compiler.probes import make_session


def linear_graph(k: int = 64, n: int = 32, *, bias: bool = True, transposed: bool = False, steps: int = 1,
                 gemm: bool = False, opset: int = 18, seed: int = 0) -> tuple[ir.Model, list[LinearLayer]]:
    """x (B, T, K) -> `steps` MatMuls sharing one weight (+ bias Add) -> outputs y0.. (B, T, N).

    transposed stores W as (N, K) behind one Transpose node shared by every step (the dynamo
    export shape); gemm builds a single Gemm(x2d, W, b, transB=1) on a rank-2 input instead.
    """
    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((k, n)) / np.sqrt(k)).astype(np.float32)
    b = rng.standard_normal(n).astype(np.float32) * 0.1
    x = ir.Value(name="x", shape=ir.Shape(["B", k] if gemm else ["B", "T", k]), type=ir.TensorType(ir.DataType.FLOAT))
    graph = ir.Graph([x], [], nodes=[], opset_imports={"": opset}, name="linear")
    stored = w.T.copy() if (transposed or gemm) else w
    wv = ir.Value(name="W", shape=ir.Shape(stored.shape), type=ir.TensorType(ir.DataType.FLOAT), const_value=ir.tensor(stored, name="W"))
    graph.register_initializer(wv)
    bv = None
    if bias:
        bv = ir.Value(name="b", shape=ir.Shape([n]), type=ir.TensorType(ir.DataType.FLOAT), const_value=ir.tensor(b, name="b"))
        graph.register_initializer(bv)
    layers = []
    if gemm:
        node = ir.node("Gemm", [x, wv, bv] if bias else [x, wv], {"transB": 1}, name="gemm")
        graph.append(node)
        node.outputs[0].name = "y0"
        graph.outputs.append(node.outputs[0])
        layers.append(LinearLayer(node, wv, None, True, bv, None, "mlp", "llm", None, "gemm", k, n))
    else:
        tr = None
        wk = wv
        if transposed:
            tr = ir.node("Transpose", [wv], {"perm": [1, 0]}, name="W_t")
            graph.append(tr)
            wk = tr.outputs[0]
        for s in range(steps):
            mm = ir.node("MatMul", [x, wk], name=f"mm{s}")
            graph.append(mm)
            out, add = mm.outputs[0], None
            if bias:
                add = ir.node("Add", [out, bv], name=f"add{s}")
                graph.append(add)
                out = add.outputs[0]
            out.name = f"y{s}"
            graph.outputs.append(out)
            layers.append(LinearLayer(mm, wv, tr, transposed, bv, add, "mlp", "action" if steps > 1 else "llm",
                                      s if steps > 1 else None, f"mm{s}", k, n))
    for o in graph.outputs:
        o.dtype = ir.DataType.FLOAT
        o.shape = ir.Shape(["B", n] if gemm else ["B", "T", n])
    return ir.Model(graph, ir_version=10), layers


def op_types(model: ir.Model) -> list[str]:
    return sorted(n.op_type for n in model.graph)


def run_ort(model: ir.Model, feeds: dict[str, np.ndarray], optimize: bool = False) -> list[np.ndarray]:
    """Run in ORT; by default with basic optimizations only, so QDQ is executed as written
    (ORT's extended level may fuse weight-only QDQ into MatMulNBits with int8 activations)."""
    level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimize else ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    return make_session(model, level=level).run(None, feeds)


def check_model(model: ir.Model) -> None:
    onnx.checker.check_model(ir.serde.serialize_model(model), full_check=True)


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))
