"""Helpers for the passes' tests: tiny hand-built linear graphs and running them in ORT."""

from __future__ import annotations

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort

from bench.block_graphs import attention_graph, linear_graph  # noqa: F401  (the tests import them from here)
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.core.probes import make_session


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


def linear_layer(model: ir.Model, node_name: str, role: str = "mlp", region: str = "llm") -> LinearLayer:
    """A LinearLayer for a hand-built MatMul(x, W) [+ Add(b)] named `node_name`."""
    node = model.graph.node(node_name)
    users = node.outputs[0].uses()
    add = users[0].node if len(users) == 1 and users[0].node.op_type == "Add" else None
    bias = next((i for i in add.inputs if i is not None and i.const_value is not None), None) if add else None
    k, n = node.inputs[1].const_value.shape
    return LinearLayer(node, node.inputs[1], None, False, bias, add, role, region, None, node_name, k, n)


def compile_results(config, buffer=None, layers=(), select: bool = True, **inputs):
    """The typed results a compile has after its roles for given layers (and, `select`, the
    layout's selection with a transforms record per selected linear, as SelectLinears opens them):
    what a compile pass's unit test starts from."""
    from qvla_compiler.ir.results import CompileInputs, Results, Roles, Selection

    config = config.resolved_for(buffer is not None)
    results = Results(CompileInputs(config, buffer, **inputs))
    layers = list(layers)
    roles = Roles(layers, {l.node.name: l.output.name for l in layers})
    results.put(roles)
    if select:
        results.put(Selection.of(roles, config))
    return results


def reparameterize(model: ir.Model, layers, selected, buffer, config) -> dict[str, dict]:
    """The compile's reparameterization passes (residual rotation, smoothing, head rotation) on
    given layers; returns what each selected linear got (the report's `transforms`)."""
    from qvla_compiler.ir.results import Selection
    from qvla_compiler.passes.rotate_head_channels import RotateHeadChannels
    from qvla_compiler.passes.rotate_residual_stream import RotateResidualStream
    from qvla_compiler.passes.smooth_linear_inputs import SmoothLinearInputs

    results = compile_results(config, buffer, layers)
    assert [l.name for l in results[Selection].selected] == [l.name for l in selected], "selected must be the layout's selection"
    for p in (RotateResidualStream(results), SmoothLinearInputs(results), RotateHeadChannels(results)):
        p(model)
    return results[Selection].transforms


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
