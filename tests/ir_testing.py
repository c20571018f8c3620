"""Helpers for the passes' tests: tiny hand-built linear graphs and running them in ORT."""

from __future__ import annotations

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.core.probes import make_session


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


def attention_graph(heads: int = 2, head_dim: int = 8, k_scale: float = 1.0, seed: int = 0, norm: bool = False) -> tuple[ir.Model, dict[str, LinearLayer]]:
    """One self-attention block over x (B, T, C): q/k/v/o linears with bias, softmax(q k^T / sqrt(d)) v.

    `k_scale` multiplies W_k and b_k: a student whose logits are k_scale times too sharp.
    `norm` puts x * gamma (an RMSNorm's affine weight) in front of q/k/v.
    Returns the model and its linears by role (region "action").
    """
    from onnx import TensorProto, helper, numpy_helper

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


def linear_layer(model: ir.Model, node_name: str, role: str = "mlp", region: str = "llm") -> LinearLayer:
    """A LinearLayer for a hand-built MatMul(x, W) [+ Add(b)] named `node_name`."""
    node = model.graph.node(node_name)
    users = node.outputs[0].uses()
    add = users[0].node if len(users) == 1 and users[0].node.op_type == "Add" else None
    bias = next((i for i in add.inputs if i is not None and i.const_value is not None), None) if add else None
    k, n = node.inputs[1].const_value.shape
    return LinearLayer(node, node.inputs[1], None, False, bias, add, role, region, None, node_name, k, n)


def reparameterize(model: ir.Model, layers, selected, buffer, config) -> dict[str, dict]:
    """The compile's reparameterization passes (residual rotation, smoothing, head rotation) on
    given layers; returns what each selected linear got (the report's `transforms`)."""
    from qvla_compiler.compiler import reparameterization_passes
    from qvla_compiler.ir.context import CompileContext
    from qvla_compiler.passes.select_linears import SelectLinears

    ctx = CompileContext(config, buffer, layers=list(layers))
    assert [l.name for l in ctx.selected] == [l.name for l in selected], "selected must be the layout's selection"
    SelectLinears(ctx)(model)
    for p in reparameterization_passes(ctx):
        p(model)
    return ctx.transforms


def block_model(act: str = "Relu", k_op: str | None = None, loop: bool = False) -> ir.Model:
    """Token ids -> embedding h0 -> one pre-norm transformer block (single-head attention, then an
    MLP fc1 -> `act` -> fc2, each added back to the stream) -> final norm -> lm_head (a graph
    output). `k_op`: K computed by that op of the normed stream instead of a linear ("input": K is
    the graph input `memory`, a cache fed from outside); `loop`: a Loop whose body holds a MatMul
    of a constant weight, applied to the block's output."""
    from onnx import TensorProto, helper, numpy_helper

    d, vocab = 8, 16
    rng = np.random.default_rng(0)
    shapes = {"emb": (vocab, d), "Wq": (d, d), "Wk": (d, d), "Wv": (d, d), "Wo": (d, d), "W1": (d, 2 * d),
              "W2": (2 * d, d), "Wlm": (d, vocab)}
    inits = [numpy_helper.from_array((rng.standard_normal(s) / np.sqrt(s[0])).astype(np.float32), n) for n, s in shapes.items()]
    for i in (1, 2, 3):
        inits += [numpy_helper.from_array(np.ones(d, np.float32), f"ln{i}_s"), numpy_helper.from_array(np.zeros(d, np.float32), f"ln{i}_b")]
    inits.append(numpy_helper.from_array(np.array(1 / np.sqrt(d), np.float32), "scale"))
    ln = lambda i, x, y: helper.make_node("LayerNormalization", [x, f"ln{i}_s", f"ln{i}_b"], [y], axis=-1, name=f"ln{i}")  # noqa: E731
    mm = lambda x, w, y: helper.make_node("MatMul", [x, w], [y], name=y)  # noqa: E731
    nodes = [helper.make_node("Gather", ["emb", "ids"], ["h0"]), ln(1, "h0", "n1"),
             mm("n1", "Wq", "q_proj"), helper.make_node(k_op, ["n1"], ["k_proj"]) if k_op else mm("n1", "Wk", "k_proj"),
             mm("n1", "Wv", "v_proj"),
             helper.make_node("Transpose", ["memory" if k_op == "input" else "k_proj"], ["kt"], perm=[0, 2, 1]), mm("q_proj", "kt", "scores"),
             helper.make_node("Mul", ["scores", "scale"], ["logits"]), helper.make_node("Softmax", ["logits"], ["p"], axis=-1),
             mm("p", "v_proj", "attn"), mm("attn", "Wo", "o_proj"), helper.make_node("Add", ["h0", "o_proj"], ["h1"]),
             ln(2, "h1", "n2"), mm("n2", "W1", "fc1"), helper.make_node(act, ["fc1"], ["hidden"]), mm("hidden", "W2", "fc2"),
             helper.make_node("Add", ["h1", "fc2"], ["h2"])]
    top = "h2"
    if loop:
        body = helper.make_graph(
            [helper.make_node("Identity", ["cond_in"], ["cond_out"]), mm("x_in", "Wbody", "body_fc"),
             helper.make_node("Add", ["x_in", "body_fc"], ["x_out"])],
            "body", [helper.make_tensor_value_info("i", TensorProto.INT64, []),
                     helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
                     helper.make_tensor_value_info("x_in", TensorProto.FLOAT, ["B", "T", d])],
            [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
             helper.make_tensor_value_info("x_out", TensorProto.FLOAT, ["B", "T", d])],
            [numpy_helper.from_array(np.eye(d, dtype=np.float32), "Wbody")])
        inits += [numpy_helper.from_array(np.array(2, np.int64), "trips"), numpy_helper.from_array(np.array(True), "true")]
        nodes.append(helper.make_node("Loop", ["trips", "true", "h2"], ["h3"], name="refine", body=body))
        top = "h3"
    nodes += [ln(3, top, "n3"), mm("n3", "Wlm", "lm_head")]
    inputs = [helper.make_tensor_value_info("ids", TensorProto.INT64, ["B", "T"])]
    if k_op == "input":
        nodes = [n for n in nodes if n.output[0] != "k_proj"]
        inputs.append(helper.make_tensor_value_info("memory", TensorProto.FLOAT, ["B", "T", d]))
    graph = helper.make_graph(nodes, "block", inputs,
                              [helper.make_tensor_value_info("lm_head", TensorProto.FLOAT, ["B", "T", vocab])], inits)
    return ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10))
