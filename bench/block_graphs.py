"""Two hand-built blocks as ONNX graphs, with their linears: what the pass tests (through
tests/ir_testing.py), tests/test_handoff.py and bench/handoff.py's small-graph rows compile.

linear_graph     x -> MatMul(s) sharing one weight (+ bias), or one Gemm
attention_graph  one self-attention block: q/k/v/o linears with bias, softmax(q k^T / sqrt(d)) v
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.ir.linear import LinearLayer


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


def attention_graph(heads: int = 2, head_dim: int = 8, k_scale: float = 1.0, seed: int = 0, norm: bool = False) -> tuple[ir.Model, dict[str, LinearLayer]]:
    """One self-attention block over x (B, T, C): q/k/v/o linears with bias, softmax(q k^T / sqrt(d)) v.

    `k_scale` multiplies W_k and b_k: a student whose logits are k_scale times too sharp.
    `norm` puts x * gamma (an RMSNorm's affine weight) in front of q/k/v.
    Returns the model and its linears by role (region "action").
    """
    c = heads * head_dim
    rng = np.random.default_rng(seed)
    inits, nodes = [], []
    for name in "qkvo":
        w = (rng.standard_normal((c, c)) / np.sqrt(c)).astype(np.float32) * (k_scale if name == "k" else 1.0)
        b = (rng.standard_normal(c) * 0.1).astype(np.float32) * (k_scale if name == "k" else 1.0)
        inits += [numpy_helper.from_array(w, f"W{name}"), numpy_helper.from_array(b, f"b{name}")]
    inits += [numpy_helper.from_array(np.array([0, 0, heads, head_dim], np.int64), "split_shape"),
              numpy_helper.from_array(np.array([0, 0, c], np.int64), "merge_shape"),
              numpy_helper.from_array(np.array(1 / np.sqrt(head_dim), np.float32), "inv_sqrt_d")]
    xin = "x"
    if norm:
        inits.append(numpy_helper.from_array((1 + 0.3 * rng.standard_normal(c)).astype(np.float32), "gamma"))
        nodes.append(helper.make_node("Mul", ["x", "gamma"], ["x_norm"], name="norm"))
        xin = "x_norm"
    for name in "qkv":
        nodes += [helper.make_node("MatMul", [xin, f"W{name}"], [f"{name}_mm"], name=f"{name}_proj"),
                  helper.make_node("Add", [f"{name}_mm", f"b{name}"], [f"{name}_lin"], name=f"{name}_bias"),
                  helper.make_node("Reshape", [f"{name}_lin", "split_shape"], [f"{name}_h"]),
                  helper.make_node("Transpose", [f"{name}_h"], [f"{name}_t"], perm=[0, 2, 3, 1] if name == "k" else [0, 2, 1, 3])]
    nodes += [helper.make_node("MatMul", ["q_t", "k_t"], ["qk"], name="qk"),
              helper.make_node("Mul", ["qk", "inv_sqrt_d"], ["logits"]),
              helper.make_node("Softmax", ["logits"], ["p"], axis=-1),
              helper.make_node("MatMul", ["p", "v_t"], ["ctx"], name="pv"),
              helper.make_node("Transpose", ["ctx"], ["ctx_t"], perm=[0, 2, 1, 3]),
              helper.make_node("Reshape", ["ctx_t", "merge_shape"], ["ctx_m"]),
              helper.make_node("MatMul", ["ctx_m", "Wo"], ["o_mm"], name="o_proj"),
              helper.make_node("Add", ["o_mm", "bo"], ["y"], name="o_bias")]
    graph = helper.make_graph(nodes, "attention", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", "T", c])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", "T", c])], inits)
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10))
    g = model.graph
    layers = {}
    for name in "qkvo":
        node, add = g.node(f"{name}_proj"), g.node(f"{name}_bias")
        layers[name] = LinearLayer(node, node.inputs[1], None, False, add.inputs[1], add, name, "action", None, f"{name}_proj", c, c)
    return model, layers
