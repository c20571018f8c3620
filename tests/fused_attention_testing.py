"""Tiny hand-built graphs of attention written as one node, for the passes' tests.

`fused_attention_graph(form, ...)`: x (B, T, C) -> [norm] -> q/k/v linears (with bias) -> [head
split] -> one attention node -> [head merge] -> o linear (with bias) -> y, where form is

    "onnx-4d"   ONNX Attention (opset 23) on (B, heads, T, d) inputs (what torch's dynamo writes)
    "onnx-3d"   ONNX Attention on (B, T, heads*d) inputs, q_num_heads / kv_num_heads attributes
    "mha"       com.microsoft MultiHeadAttention (opset 17), 3-D
    "gqa"       com.microsoft GroupQueryAttention (opset 17), 3-D; `packed`: one QKV linear

and norm None | "rms" (RMSNormalization, opset 23) | "simplified" (SimplifiedLayerNormalization) |
"skip-simplified" / "skip" (com.microsoft Skip(Simplified)LayerNormalization of x + r, r a second
input). Returns the model and its linears by role ("q" is the QKV linear when packed).
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir
from onnx import TensorProto, helper, numpy_helper

from qvla_compiler.ir.linear import LinearLayer


def fused_attention_graph(form: str = "onnx-4d", *, heads: int = 2, kv_heads: int | None = None, head_dim: int = 8,
                          norm: str | None = None, mask: str | None = None, causal: bool = False,
                          scale: float | None = None, softcap: float = 0.0, past: int = 0, packed: bool = False,
                          k_scale: float = 1.0, region: str = "action", seed: int = 0,
                          ) -> tuple[ir.Model, dict[str, LinearLayer]]:
    """See the module docstring. mask: None | "float" | "bool" (an attn_mask input of the ONNX op,
    graph input "mask" of shape (B, 1, T, T + past), batch first like every calibration input); past: length P of past_key/past_value graph inputs
    (ONNX op); k_scale multiplies W_k, b_k (a student with k_scale-times sharper logits)."""
    kv_heads = kv_heads or heads
    c, ckv = heads * head_dim, kv_heads * head_dim
    rng = np.random.default_rng(seed)
    onnx_op = form.startswith("onnx")
    inits, nodes = [], []
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", "T", c])]

    def const(name, array):
        inits.append(numpy_helper.from_array(np.asarray(array), name))
        return name

    widths = {"q": c, "k": ckv, "v": ckv, "o": c}
    if packed:
        widths = {"q": c + 2 * ckv, "o": c}
    for name, n in widths.items():
        fan_in = c
        w = (rng.standard_normal((fan_in, n)) / np.sqrt(fan_in)).astype(np.float32)
        b = (rng.standard_normal(n) * 0.1).astype(np.float32)
        if name == "k":
            w, b = w * k_scale, b * k_scale
        if name == "q" and packed:
            w[:, c:c + ckv] *= k_scale
            b[c:c + ckv] *= k_scale
        const(f"W{name}", w), const(f"b{name}", b)

    xin = "x"
    gamma = (1 + 0.3 * rng.standard_normal(c)).astype(np.float32)
    if norm == "rms":
        nodes.append(helper.make_node("RMSNormalization", ["x", const("gamma", gamma)], ["x_norm"], axis=-1,
                                      epsilon=1e-5, name="norm"))
    elif norm == "simplified":
        nodes.append(helper.make_node("SimplifiedLayerNormalization", ["x", const("gamma", gamma)], ["x_norm"],
                                      axis=-1, epsilon=1e-5, name="norm"))
    elif norm in ("skip-simplified", "skip"):
        inputs.append(helper.make_tensor_value_info("r", TensorProto.FLOAT, ["B", "T", c]))
        extra = [const("beta", (0.1 * rng.standard_normal(c)).astype(np.float32))] if norm == "skip" else []
        op = "SkipSimplifiedLayerNormalization" if norm == "skip-simplified" else "SkipLayerNormalization"
        nodes.append(helper.make_node(op, ["x", "r", const("gamma", gamma), *extra], ["x_norm"], epsilon=1e-5,
                                      domain="com.microsoft", name="norm"))
    elif norm is not None:
        raise ValueError(norm)
    if norm is not None:
        xin = "x_norm"

    const("split_q", np.array([0, 0, heads, head_dim], np.int64))
    const("split_kv", np.array([0, 0, kv_heads, head_dim], np.int64))
    const("merge", np.array([0, 0, c], np.int64))
    sides = {}
    for name in ("q",) if packed else ("q", "k", "v"):
        nodes += [helper.make_node("MatMul", [xin, f"W{name}"], [f"{name}_mm"], name=f"{name}_proj"),
                  helper.make_node("Add", [f"{name}_mm", f"b{name}"], [f"{name}_lin"], name=f"{name}_bias")]
        sides[name] = f"{name}_lin"
        if form == "onnx-4d":
            nodes += [helper.make_node("Reshape", [f"{name}_lin", "split_q" if name == "q" else "split_kv"], [f"{name}_h"]),
                      helper.make_node("Transpose", [f"{name}_h"], [f"{name}_t"], perm=[0, 2, 1, 3])]
            sides[name] = f"{name}_t"

    attrs = {}
    if scale is not None:
        attrs["scale"] = scale
    outputs = ["ctx"]
    if onnx_op:
        if form == "onnx-3d":
            attrs.update(q_num_heads=heads, kv_num_heads=kv_heads)
        if causal:
            attrs["is_causal"] = 1
        if softcap:
            attrs["softcap"] = softcap
        ins = [sides["q"], sides["k"], sides["v"]]
        if mask is not None:
            inputs.append(helper.make_tensor_value_info("mask", TensorProto.BOOL if mask == "bool" else TensorProto.FLOAT,
                                                        ["B", 1, "T", "TK"]))
        if mask is not None or past:
            ins.append("mask" if mask is not None else "")
        if past:
            for name in ("past_k", "past_v"):
                inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", kv_heads, past, head_dim]))
            ins += ["past_k", "past_v"]
            outputs += ["present_k", "present_v"]
        nodes.append(helper.make_node("Attention", ins, outputs, name="attention", **attrs))
    elif form == "mha":
        if causal:
            attrs["unidirectional"] = 1
        nodes.append(helper.make_node("MultiHeadAttention", [sides["q"], sides["k"], sides["v"]], outputs,
                                      name="attention", domain="com.microsoft", num_heads=heads, **attrs))
    elif form == "gqa":
        if softcap:
            attrs["softcap"] = softcap
        # seqlens_k = T - 1 for every batch row, total_sequence_length = T (a prompt without cache)
        nodes += [helper.make_node("Shape", ["x"], ["x_shape"]),
                  helper.make_node("Gather", ["x_shape", const("one", np.array(1, np.int64))], ["t64"]),
                  helper.make_node("Cast", ["t64"], ["total"], to=TensorProto.INT32),
                  helper.make_node("Sub", ["total", const("one32", np.array(1, np.int32))], ["t_minus_1"]),
                  helper.make_node("Shape", ["x"], ["batch"], start=0, end=1),
                  helper.make_node("Expand", ["t_minus_1", "batch"], ["seqlens_k"])]
        qkv = [sides["q"], "", ""] if packed else [sides["q"], sides["k"], sides["v"]]
        nodes.append(helper.make_node("GroupQueryAttention", [*qkv, "", "", "seqlens_k", "total"],
                                      ["ctx", "present_k", "present_v"], name="attention", domain="com.microsoft",
                                      num_heads=heads, kv_num_heads=kv_heads, **attrs))
    else:
        raise ValueError(form)
    merged = "ctx"
    if form == "onnx-4d":
        nodes += [helper.make_node("Transpose", ["ctx"], ["ctx_t"], perm=[0, 2, 1, 3]),
                  helper.make_node("Reshape", ["ctx_t", "merge"], ["ctx_m"])]
        merged = "ctx_m"
    nodes += [helper.make_node("MatMul", [merged, "Wo"], ["o_mm"], name="o_proj"),
              helper.make_node("Add", ["o_mm", "bo"], ["y"], name="o_bias")]
    graph = helper.make_graph(nodes, "fused_attention", inputs,
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", "T", c])], inits)
    opsets = [helper.make_opsetid("", 23 if onnx_op or norm == "rms" else 17)]
    if not onnx_op or norm in ("skip-simplified", "skip"):
        opsets.append(helper.make_opsetid("com.microsoft", 1))
    model = ir.from_proto(helper.make_model(graph, opset_imports=opsets, ir_version=10))
    g = model.graph
    layers = {}
    for name, n in widths.items():
        node, add = g.node(f"{name}_proj"), g.node(f"{name}_bias")
        layers[name] = LinearLayer(node, node.inputs[1], None, False, add.inputs[1], add, name, region, None,
                                   f"{name}_proj", c, n)
    return model, layers


def feeds_for(model: ir.Model, batch: int = 3, tokens: int = 5, seed: int = 0) -> dict[str, np.ndarray]:
    """Random feeds for a fused_attention_graph: x (and r) normal, a mask (B, 1, T, T + P)."""
    rng = np.random.default_rng(seed)
    inputs = {v.name: v for v in model.graph.inputs}
    c = inputs["x"].shape[2]
    feeds = {"x": rng.standard_normal((batch, tokens, c)).astype(np.float32)}
    if "r" in inputs:
        feeds["r"] = rng.standard_normal((batch, tokens, c)).astype(np.float32)
    past = inputs["past_k"].shape[2] if "past_k" in inputs else 0
    for name in ("past_k", "past_v"):
        if name in inputs:
            shape = [batch, inputs[name].shape[1], past, inputs[name].shape[3]]
            feeds[name] = rng.standard_normal(shape).astype(np.float32)
    if "mask" in inputs:
        shape = (batch, 1, tokens, tokens + past)
        if inputs["mask"].dtype == ir.DataType.BOOL:
            feeds["mask"] = rng.random(shape) > 0.3
            feeds["mask"][..., 0] = True
        else:
            feeds["mask"] = np.where(rng.random(shape) > 0.3, 0.0, -1e9).astype(np.float32)
            feeds["mask"][..., 0] = 0.0
    return feeds
