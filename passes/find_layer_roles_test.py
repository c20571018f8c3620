import numpy as np
import onnx_ir as ir
import pytest

from qvla_compiler.passes.find_layer_roles import FindLayerRolesPass, LayerRoleError, find_layer_roles

D = 8


class _Builder:
    """Tiny graph builder: inputs, initializers and single-output nodes named after their weight."""

    def __init__(self):
        self.graph = ir.Graph([], [], nodes=[], opset_imports={"": 18}, name="g")
        self.rng = np.random.default_rng(0)

    def input(self, name, shape, dtype=ir.DataType.FLOAT):
        value = ir.Value(name=name, shape=ir.Shape(shape), type=ir.TensorType(dtype))
        self.graph.inputs.append(value)
        return value

    def const(self, name, array, dtype=np.float32):
        if name in self.graph.initializers:
            return self.graph.initializers[name]
        tensor = ir.tensor(np.asarray(array, dtype=dtype), name=name)
        value = ir.Value(name=name, shape=tensor.shape, type=ir.TensorType(tensor.dtype), const_value=tensor)
        self.graph.register_initializer(value)
        return value

    def op(self, op_type, inputs, name=None, **attrs):
        node = ir.node(op_type, inputs, attrs, name=name or f"{op_type}_{len(self.graph)}")
        self.graph.append(node)
        return node.outputs[0]

    def linear(self, x, name, k=D, n=D, bias=False):
        y = self.op("MatMul", [x, self.const(f"{name}.weight", self.rng.standard_normal((k, n)))], name=name)
        return self.op("Add", [y, self.const(f"{name}.bias", np.zeros(n))], name=f"{name}.add") if bias else y

    def attention(self, x, prefix, ctx=None, cache=None):
        """Single-head attention: q from x, k/v from ctx (or x); k optionally appended to a cache."""
        ctx = x if ctx is None else ctx
        q, k, v = (self.linear(src, f"{prefix}{r}_proj", bias=True) for r, src in (("q", x), ("k", ctx), ("v", ctx)))
        if cache is not None:
            k = self.op("Concat", [cache, k], axis=1)
        scores = self.op("MatMul", [q, self.op("Transpose", [k], perm=[0, 2, 1])])
        probs = self.op("Softmax", [self.op("Div", [scores, self.const(f"{prefix}scale", np.sqrt(D))])], axis=-1)
        return self.linear(self.op("MatMul", [probs, v]), f"{prefix}o_proj")

    def model(self, *outputs):
        self.graph.outputs.extend(outputs)
        return ir.Model(self.graph, ir_version=10)


def _roles(layers):
    return {layer.name: layer.role for layer in layers}


def test_single_attention_block_has_q_k_v_o_and_no_activation_matmul():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    layers = find_layer_roles(b.model(b.op("Add", [x, b.attention(x, "")])))
    assert _roles(layers) == {"q_proj": "q", "k_proj": "k", "v_proj": "v", "o_proj": "o"}  # QK^T, PV excluded
    q = next(layer for layer in layers if layer.role == "q")
    assert q.bias is not None and q.bias_add is not None and q.output is q.bias_add.outputs[0]
    assert not q.transposed and (q.in_features, q.out_features) == (D, D)
    assert {layer.region for layer in layers} == {"io"} and all(layer.step is None for layer in layers)


def test_multi_head_rope_mask_and_prefix_cache_concat():
    b = _Builder()
    x, cache = b.input("x", ["B", 4, D]), b.input("past_k", ["B", 2, 4, 4])
    heads = lambda v: b.op("Transpose", [b.op("Reshape", [v, b.const("hs", [0, 0, 2, 4], np.int64)])], perm=[0, 2, 1, 3])
    q, k, v = (heads(b.linear(x, f"{r}_proj")) for r in "qkv")
    q = b.op("Add", [b.op("Mul", [q, b.const("cos", np.ones(4))]), b.op("Neg", [q])])  # RoPE-like arithmetic
    k = b.op("Concat", [cache, k], axis=2)
    scores = b.op("Add", [b.op("MatMul", [q, b.op("Transpose", [k], perm=[0, 1, 3, 2])]), b.const("mask", np.zeros((4, 6)))])
    attn = b.op("MatMul", [b.op("Softmax", [scores], axis=-1), b.op("Concat", [cache, v], axis=2)])
    merged = b.op("Reshape", [b.op("Transpose", [attn], perm=[0, 2, 1, 3]), b.const("ms", [0, 0, D], np.int64)])
    layers = find_layer_roles(b.model(b.linear(merged, "o_proj")))
    assert _roles(layers) == {"q_proj": "q", "k_proj": "k", "v_proj": "v", "o_proj": "o"}


def test_fused_qkv_projection_is_q():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    qkv = b.linear(x, "qkv", n=3 * D)
    q, k, v = (b.op("Slice", [qkv, b.const(f"s{i}", [i * D], np.int64),
                              b.const(f"e{i}", [(i + 1) * D], np.int64), b.const("axis", [2], np.int64)]) for i in range(3))
    probs = b.op("Softmax", [b.op("MatMul", [q, b.op("Transpose", [k], perm=[0, 2, 1])])], axis=-1)
    layers = find_layer_roles(b.model(b.linear(b.op("MatMul", [probs, v]), "proj")))
    assert _roles(layers) == {"qkv": "q", "proj": "o"}  # one role per linear: q wins over k and v


def _mlp(b, x, up_weight):
    """x -> MatMul(x, W) -> Relu -> Gemm(h, W2, b2, transB=1) -> Add(x, .)"""
    h = b.op("Relu", [b.op("MatMul", [x, up_weight], name="fc1")])
    y = b.op("Gemm", [h, b.const("fc2.weight", np.ones((D, 2 * D))), b.const("fc2.bias", np.zeros(D))],
             name="fc2", transB=1)
    return b.op("Add", [x, y])


def test_weight_through_one_shared_transpose_and_gemm_transb():
    b = _Builder()
    x = b.input("x", ["B", D])
    w_t = b.op("Transpose", [b.const("fc1.weight", np.ones((2 * D, D)))], perm=[1, 0], name="fc1.t")
    layers = find_layer_roles(b.model(_mlp(b, _mlp(b, x, w_t), w_t)))
    assert [layer.role for layer in layers] == ["mlp"] * 4
    fc1a, fc2, fc1b, _ = layers
    assert fc1a.weight is fc1b.weight and fc1a.weight.name == "fc1.weight"
    assert fc1a.weight_transpose is fc1b.weight_transpose is w_t.producer()
    assert fc1a.transposed and (fc1a.in_features, fc1a.out_features) == (D, 2 * D)
    assert fc2.transposed and fc2.weight_transpose is None and fc2.bias.name == "fc2.bias" and fc2.bias_add is None
    assert (fc2.in_features, fc2.out_features) == (2 * D, D)


def test_mlp_on_a_flattened_input_with_reshapes_between_the_linears():
    """x (B, T, D) -> Reshape (B*T, D) -> Gemm fc1 -> Reshape -> Gelu -> Reshape -> Gemm fc2 ->
    Reshape (B, T, D) -> Add(x, .): how a TorchScript export of linears on 2-D inputs looks."""
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    flat = b.const("flat", [-1, D], np.int64)
    h = b.op("Gemm", [b.op("Reshape", [x, flat]), b.const("fc1.weight", np.ones((2 * D, D))),
                      b.const("fc1.bias", np.zeros(2 * D))], name="fc1", transB=1)
    h = b.op("Reshape", [b.op("Gelu", [b.op("Reshape", [h, b.const("s3", [-1, 4, 2 * D], np.int64)])]),
                         b.const("s2", [-1, 2 * D], np.int64)])
    y = b.op("Gemm", [h, b.const("fc2.weight", np.ones((D, 2 * D))), b.const("fc2.bias", np.zeros(D))],
             name="fc2", transB=1)
    out = b.op("Add", [x, b.op("Reshape", [y, b.const("back", [-1, 4, D], np.int64)])])
    assert _roles(find_layer_roles(b.model(out))) == {"fc1": "mlp", "fc2": "mlp"}


def test_swiglu_gate_up_down_are_mlp():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    gate, up = b.linear(x, "gate_proj", n=2 * D), b.linear(x, "up_proj", n=2 * D)
    hidden = b.op("Mul", [b.op("Mul", [gate, b.op("Sigmoid", [gate])]), up])
    layers = find_layer_roles(b.model(b.op("Add", [x, b.linear(hidden, "down_proj", k=2 * D)])))
    assert _roles(layers) == {"gate_proj": "mlp", "up_proj": "mlp", "down_proj": "mlp"}
    assert {l.rule for l in layers} == {"mlp"}


def test_activation_chain_without_residual_is_not_an_mlp():
    b = _Builder()
    x = b.input("x", ["B", D])
    model = b.model(b.linear(b.op("Relu", [b.linear(x, "fc_in")]), "fc_out"))
    with pytest.raises(LayerRoleError, match="no Softmax attention or MLP.*--role-override"):
        find_layer_roles(model)
    layers = find_layer_roles(model, overrides=[("fc_in", "mlp"), ("fc_o*", "mlp"), ("fc_out", "other")])
    assert _roles(layers) == {"fc_in": "mlp", "fc_out": "other"}  # later overrides win


def test_matmul_of_two_activations_is_not_a_linear():
    b = _Builder()
    x, y = b.input("x", ["B", 4, D]), b.input("y", ["B", D, 4])
    with pytest.raises(LayerRoleError, match="no linear layer"):
        find_layer_roles(b.model(b.op("MatMul", [x, y])))


def test_unknown_override_role_and_noise_input_are_rejected():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    model = b.model(b.op("Add", [x, b.attention(x, "")]))
    with pytest.raises(LayerRoleError, match="unknown role 'qkv'"):
        find_layer_roles(model, [("*", "qkv")])
    with pytest.raises(LayerRoleError, match="'noise' is not a graph input"):
        find_layer_roles(model, noise_input="noise")


def _cross_attention_policy(steps=2):
    """tokens -> Gather -> ctx linear (llm); per Euler step: noise-side q/o, ctx-side k/v."""
    b = _Builder()
    tokens, x = b.input("tokens", ["B", 3], ir.DataType.INT64), b.input("noise", ["B", 4, D])
    ctx = b.linear(b.op("Gather", [b.const("embed", np.ones((16, D))), tokens]), "ctx_proj")
    # positions from the noise's shape only: Range(0, H) -> sinusoid -> linear stays io
    length = b.op("Gather", [b.op("Shape", [x]), b.const("axis1", 1, np.int64)])
    positions = b.op("Range", [b.const("zero", 0, np.int64), length, b.const("one", 1, np.int64)])
    angles = b.op("Mul", [b.op("Unsqueeze", [b.op("Cast", [positions], to=ir.DataType.FLOAT), b.const("ax", [1], np.int64)]),
                          b.const("freqs", np.ones((1, D)))])
    pos = b.linear(b.op("Sin", [angles]), "pos_proj")
    for step in range(steps):
        h = b.op("Add", [b.linear(x, f"in_proj{step}"), pos])
        v = b.linear(b.op("Add", [h, b.attention(h, f"s{step}.", ctx=ctx)]), f"out_proj{step}")
        x = b.op("Add", [x, b.op("Mul", [v, b.const(f"dt{step}", 0.5)])])
    return b.model(x)


def test_regions_and_steps_follow_the_euler_chain():
    layers = {layer.name: layer for layer in find_layer_roles(_cross_attention_policy())}
    assert (layers["ctx_proj"].role, layers["ctx_proj"].region, layers["ctx_proj"].step) == ("other", "llm", None)
    assert (layers["pos_proj"].role, layers["pos_proj"].region, layers["pos_proj"].step) == ("other", "io", None)
    for step in range(2):
        for name, role in (("in_proj", "other"), ("s.q_proj", "q"), ("s.k_proj", "k"), ("s.v_proj", "v"),
                           ("s.o_proj", "o"), ("out_proj", "other")):
            full = name.replace("s.", f"s{step}.") if name.startswith("s.") else f"{name}{step}"
            # k/v read only the token context, yet they serve action queries: cross-attention
            assert (layers[full].role, layers[full].region, layers[full].step) == (role, "action", step), full


def test_pass_writes_metadata_once():
    model = _cross_attention_policy(steps=1)
    first = FindLayerRolesPass()(model)
    assert first.modified
    props = {n.name: dict(n.metadata_props) for n in model.graph if "qvla.role" in n.metadata_props}
    assert props["s0.k_proj"] == {"qvla.role": "k", "qvla.region": "action", "qvla.step": "0", "qvla.name": "s0.k_proj"}
    assert props["ctx_proj"] == {"qvla.role": "other", "qvla.region": "llm", "qvla.name": "ctx_proj"}
    assert not FindLayerRolesPass()(model).modified


def _rope_scatter(b, x, name):
    """SmolVLA's apply_rope: both rotated halves written into an empty tensor with ScatterND."""
    half = [b.op("Slice", [x, b.const(f"{name}s{i}", [i * D // 2], np.int64), b.const(f"{name}e{i}", [(i + 1) * D // 2], np.int64),
                           b.const("last", [-1], np.int64)]) for i in range(2)]
    first = b.op("Sub", [b.op("Mul", [half[0], b.const("cos", np.ones(D // 2))]), b.op("Mul", [half[1], b.const("sin", np.ones(D // 2))])])
    second = b.op("Add", [b.op("Mul", [half[1], b.const("cos", 0)]), b.op("Mul", [half[0], b.const("sin", 0)])])
    out = b.const("empty", np.zeros((1, 4, D)))
    for i, update in enumerate((first, second)):
        out = b.op("ScatterND", [out, b.const(f"idx{i}", np.zeros((1, 4, D // 2, 3)), np.int64), update])
    return out


def test_rope_written_with_scatternd_is_walked_through():
    b = _Builder()
    x = b.input("x", [1, 4, D])
    q, k = (_rope_scatter(b, b.linear(x, f"{r}_proj"), r) for r in "qk")
    probs = b.op("Softmax", [b.op("MatMul", [q, b.op("Transpose", [k], perm=[0, 2, 1])])], axis=-1)
    layers = find_layer_roles(b.model(b.linear(b.op("MatMul", [probs, b.linear(x, "v_proj")]), "o_proj")))
    assert _roles(layers) == {"q_proj": "q", "k_proj": "k", "v_proj": "v", "o_proj": "o"}


def _reprojected_cache(extra_k_reader=False):
    """The VLM layer's K/V (from tokens) are read only by the expert's k/v projections (SmolVLA's cross-attention
    layer); extra_k_reader adds a second linear into the expert's K input, so vlm_k is not its sole source."""
    b = _Builder()
    tokens, x = b.input("tokens", ["B", 3], ir.DataType.INT64), b.input("noise", ["B", 4, D])
    ctx = b.op("Gather", [b.const("embed", np.ones((16, D))), tokens])
    vlm_k, vlm_v = b.linear(ctx, "vlm_k", bias=True), b.linear(ctx, "vlm_v")
    if extra_k_reader:
        vlm_k = b.op("Add", [vlm_k, b.linear(ctx, "side")])
    k = b.linear(b.op("Reshape", [vlm_k, b.const("flat", [0, 0, D], np.int64)]), "exp_k")
    scores = b.op("MatMul", [b.linear(x, "exp_q"), b.op("Transpose", [k], perm=[0, 2, 1])])
    attn = b.op("MatMul", [b.op("Softmax", [scores], axis=-1), b.linear(vlm_v, "exp_v")])
    out = b.linear(attn, "exp_o")
    out.dtype, out.shape = ir.DataType.FLOAT, ir.Shape(["B", 4, D])  # the velocity, shaped like the noise
    return {layer.name: (layer.role, layer.region) for layer in find_layer_roles(b.model(out))}


def test_kv_projected_again_by_the_expert_keeps_its_k_v_role():
    assert _reprojected_cache() == {"vlm_k": ("k", "llm"), "vlm_v": ("v", "llm"), "exp_k": ("k", "action"),
                                    "exp_v": ("v", "action"), "exp_q": ("q", "action"), "exp_o": ("o", "action")}
    mixed = _reprojected_cache(extra_k_reader=True)
    assert mixed["vlm_k"] == mixed["side"] == ("other", "llm") and mixed["vlm_v"] == ("v", "llm")


def _denoise_step(*float_inputs):
    """velocity = o(attention(q(x_t), k/v(features))) + x_t, with no image or token input."""
    b = _Builder()
    inputs = {name: b.input(name, shape) for name, shape in float_inputs}
    x_t = inputs["x_t"]
    out = b.op("Add", [x_t, b.attention(x_t, "", ctx=inputs.get("features"))])
    out.dtype, out.shape = ir.DataType.FLOAT, ir.Shape(["B", 4, D])
    return {layer.name: layer.region for layer in find_layer_roles(b.model(out))}


def test_noise_of_a_denoise_step_without_context_is_the_input_shaped_like_the_output():
    assert set(_denoise_step(("features", ["B", 5, D]), ("x_t", ["B", 4, D])).values()) == {"action"}
    assert set(_denoise_step(("x_t", ["B", 4, D])).values()) == {"io"}  # one input: a plain block, not a policy
    assert set(_denoise_step(("features", ["B", 4, D]), ("x_t", ["B", 4, D])).values()) == {"io"}  # ambiguous


# --- attention as one node: ONNX Attention (opset 23), com.microsoft MHA / GQA / Attention ----------


@pytest.mark.parametrize("kwargs", [
    dict(form="onnx-4d"), dict(form="onnx-4d", kv_heads=1, mask="float", causal=True),
    dict(form="onnx-3d"), dict(form="onnx-3d", kv_heads=1, scale=0.3, softcap=5.0),
    dict(form="onnx-4d", mask="bool", past=3), dict(form="onnx-4d", norm="rms"),
    dict(form="mha", norm="simplified"), dict(form="mha", norm="skip-simplified", causal=True),
    dict(form="gqa", kv_heads=1, norm="skip"), dict(form="gqa", packed=True, kv_heads=1)],
    ids=lambda kw: "-".join(f"{k}={v}" for k, v in kw.items()))
def test_fused_attention_inputs_are_q_k_v_and_its_reader_is_o(kwargs):
    from fused_attention_testing import fused_attention_graph

    model, _ = fused_attention_graph(**kwargs)
    expected = {"q_proj": "q", "o_proj": "o"} if kwargs.get("packed") else \
        {"q_proj": "q", "k_proj": "k", "v_proj": "v", "o_proj": "o"}  # packed QKV: one fused projection, q
    assert _roles(find_layer_roles(model)) == expected


def test_microsoft_attention_projects_qkv_inside_so_only_its_reader_is_o():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    node = ir.node("Attention", [x, b.const("qkv.weight", np.ones((D, 3 * D))), b.const("qkv.bias", np.zeros(3 * D))],
                   {"num_heads": 2}, domain="com.microsoft", name="attention")
    b.graph.append(node)
    layers = find_layer_roles(b.model(b.op("Add", [x, b.linear(node.outputs[0], "o_proj")])))
    assert _roles(layers) == {"o_proj": "o"}


def _fused_policy(kind: str):
    """tokens -> Gather -> ctx linears (llm); one Euler step of an action head whose ONNX Attention
    (4-D) takes q from the noise and K/V by `kind`: "cross" from the token context, "prefix" the
    context's K/V concatenated in front of its own, "past" the context's K/V as past_key/past_value."""
    b = _Builder()
    tokens, x = b.input("tokens", ["B", 3], ir.DataType.INT64), b.input("noise", ["B", 4, D])
    ctx = b.op("Gather", [b.const("embed", np.ones((16, D))), tokens])
    heads = lambda v: b.op("Transpose", [b.op("Reshape", [v, b.const("hs", [0, 0, 2, D // 2], np.int64)])],
                           perm=[0, 2, 1, 3])
    h = b.linear(x, "in_proj")
    q = heads(b.linear(h, "q_proj", bias=True))
    src = ctx if kind == "cross" else h
    k, v = heads(b.linear(src, "k_proj", bias=True)), heads(b.linear(src, "v_proj", bias=True))
    inputs = [q, k, v]
    if kind != "cross":
        pk, pv = heads(b.linear(ctx, "prefix_k")), heads(b.linear(ctx, "prefix_v"))
        if kind == "prefix":
            inputs = [q, b.op("Concat", [pk, k], axis=2), b.op("Concat", [pv, v], axis=2)]
        else:
            inputs = [q, k, v, None, pk, pv]
    node = ir.node("Attention", inputs, {}, num_outputs=3 if kind == "past" else 1, name="attention")
    b.graph.append(node)
    merged = b.op("Reshape", [b.op("Transpose", [node.outputs[0]], perm=[0, 2, 1, 3]), b.const("ms", [0, 0, D], np.int64)])
    velocity = b.linear(b.op("Add", [h, b.linear(merged, "o_proj")]), "out_proj")
    b.graph.opset_imports[""] = 23
    return {l.name: (l.role, l.region, l.step) for l in find_layer_roles(b.model(b.op("Add", [x, b.op("Mul", [velocity, b.const("dt", 0.5)])])))}


def test_fused_cross_attention_kv_over_the_context_are_action():
    assert _fused_policy("cross") == {"in_proj": ("other", "action", 0), "q_proj": ("q", "action", 0),
                                      "k_proj": ("k", "action", 0), "v_proj": ("v", "action", 0),
                                      "o_proj": ("o", "action", 0), "out_proj": ("other", "action", 0)}


@pytest.mark.parametrize("kind", ["prefix", "past"])
def test_fused_joint_prefix_attention_keeps_the_prefix_kv_llm(kind):
    roles = _fused_policy(kind)
    assert roles["prefix_k"] == ("k", "llm", None) and roles["prefix_v"] == ("v", "llm", None)
    assert {n: roles[n] for n in ("q_proj", "k_proj", "v_proj", "o_proj")} == {
        "q_proj": ("q", "action", 0), "k_proj": ("k", "action", 0), "v_proj": ("v", "action", 0), "o_proj": ("o", "action", 0)}


@pytest.mark.parametrize("op", ["SkipSimplifiedLayerNormalization", "SkipLayerNormalization"])
def test_mlp_whose_residual_add_is_fused_into_a_skip_norm(op):
    """ORT's optimizer: norm(x + attn) and the sum in one node (output 0 and 3); the MLP's residual Add
    is the next Skip norm, reading the sum and the down projection's output."""
    b = _Builder()
    x, attn = b.input("x", ["B", 4, D]), b.input("attn", ["B", 4, D])
    extra = [b.const("beta", np.zeros(D))] if op == "SkipLayerNormalization" else []
    first = ir.node(op, [x, attn, b.const("gamma", np.ones(D)), *extra], {}, domain="com.microsoft", num_outputs=4, name="n1")
    b.graph.append(first)
    hidden = b.op("Gelu", [b.linear(first.outputs[0], "fc1", n=2 * D)])
    second = ir.node(op, [b.linear(hidden, "fc2", k=2 * D), first.outputs[3], b.const("gamma2", np.ones(D)), *extra], {},
                     domain="com.microsoft", name="n2")
    b.graph.append(second)
    assert _roles(find_layer_roles(b.model(second.outputs[0]))) == {"fc1": "mlp", "fc2": "mlp"}


def test_mlp_behind_a_castlike_norm_and_with_a_cast_bias():
    """Low-precision exports (issue 18's corpus, classes F8b): dynamo writes an RMSNorm computed
    in float32 and cast back with CastLike(normed, x); TorchScript bfloat16 casts each bias
    (Add(MatMul, Cast(bias))). Neither the CastLike nor the bias Add hides the residual stream."""
    b = _Builder()
    x = b.input("x", ["B", 4, D], ir.DataType.FLOAT16)
    x32 = b.op("Cast", [x], to=ir.DataType.FLOAT)
    rms = b.op("Sqrt", [b.op("ReduceMean", [b.op("Mul", [x32, x32]), b.const("axes", [-1], np.int64)], keepdims=1)])
    normed = b.op("CastLike", [b.op("Div", [x32, rms]), x])
    h = b.op("Gelu", [b.linear(normed, "fc1", n=2 * D)])
    y = b.op("MatMul", [h, b.const("fc2.weight", np.ones((2 * D, D)), np.float16)], name="fc2")
    y = b.op("Add", [y, b.op("Cast", [b.const("fc2.bias", np.zeros(D))], to=ir.DataType.FLOAT16)], name="fc2.add")
    out = b.op("Add", [x, y])
    assert _roles(find_layer_roles(b.model(out))) == {"fc1": "mlp", "fc2": "mlp"}


def test_steps_follow_the_euler_chain_through_the_output_de_normalisation():
    """clamp(x_N * std + mean), as a policy returns actions in env units: the steps stay told apart."""
    model = _cross_attention_policy()
    b_out = model.graph.outputs.pop()
    std = ir.Value(name="std", shape=ir.Shape([D]), type=ir.TensorType(ir.DataType.FLOAT), const_value=ir.tensor(np.ones(D, np.float32) * 2, name="std"))
    mean = ir.Value(name="mean", shape=ir.Shape([D]), type=ir.TensorType(ir.DataType.FLOAT), const_value=ir.tensor(np.zeros(D, np.float32), name="mean"))
    model.graph.register_initializer(std), model.graph.register_initializer(mean)
    scaled = ir.node("Mul", [b_out, std])
    shifted = ir.node("Add", [scaled.outputs[0], mean])
    clamped = ir.node("Clip", [shifted.outputs[0]])
    for node in (scaled, shifted, clamped):
        model.graph.append(node)
    model.graph.outputs.append(clamped.outputs[0])
    layers = {layer.name: layer for layer in find_layer_roles(model)}
    assert [layers[f"s{step}.q_proj"].step for step in range(2)] == [0, 1]
    assert [layers[f"out_proj{step}"].step for step in range(2)] == [0, 1]


def _mlp_branch(b, h, prefix):
    return b.linear(b.op("Gelu", [b.linear(h, f"{prefix}fc1", n=2 * D)]), f"{prefix}fc2", k=2 * D)


def _layer_norm(b, x, name):
    return b.op("LayerNormalization", [x, b.const(f"{name}.g", np.ones(D)), b.const(f"{name}.b", np.zeros(D))], axis=-1)


@pytest.mark.parametrize("form", ["gptj", "neox", "falcon"])
def test_parallel_residual_block_mlp_is_found(form):
    """x + attn(ln(x)) + mlp(ln(x)): GPT-J / Phi (one norm, (attn + mlp) + x), GPT-NeoX (a norm each,
    (mlp + attn) + x), Falcon (mlp += attn; x + mlp). The MLP's sum joins the stream one Add later."""
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    for layer in range(2):
        h = _layer_norm(b, x, f"ln{layer}")
        attn = b.attention(h, f"l{layer}.")
        mlp = _mlp_branch(b, _layer_norm(b, x, f"ln{layer}m") if form == "neox" else h, f"l{layer}.")
        if form == "gptj":
            x = b.op("Add", [b.op("Add", [attn, mlp]), x])
        elif form == "neox":
            x = b.op("Add", [b.op("Add", [mlp, attn]), x])
        else:
            x = b.op("Add", [x, b.op("Add", [mlp, attn])])
    layers = find_layer_roles(b.model(x))
    assert {l.rule for l in layers if l.role == "mlp"} == {"mlp-parallel"}
    roles = _roles(layers)
    assert roles == {f"l{i}.{n}": r for i in range(2) for n, r in (("q_proj", "q"), ("k_proj", "k"), ("v_proj", "v"),
                                                                  ("o_proj", "o"), ("fc1", "mlp"), ("fc2", "mlp"))}


def test_two_activation_branches_summed_without_the_stream_are_not_an_mlp():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    y = b.op("Add", [_mlp_branch(b, x, "a."), _mlp_branch(b, x, "b.")])
    with pytest.raises(LayerRoleError, match="no Softmax attention or MLP"):
        find_layer_roles(b.model(b.op("Add", [y, y])))


def _packed_attention(b, x, name, split):
    """One in_proj (D -> 3D) picked apart into q, k, v; torch's nn.MultiheadAttention (`gather`:
    Reshape (.., 3, D) then proj[0], proj[1], proj[2]) or a Slice per part (`slice`)."""
    qkv = b.linear(x, f"{name}.in_proj", n=3 * D, bias=True)
    if split == "gather":
        packed = b.op("Transpose", [b.op("Reshape", [qkv, b.const("p3", [0, 0, 3, D], np.int64)])], perm=[2, 0, 1, 3])
        q, k, v = (b.op("Gather", [packed, b.const(f"i{i}", i, np.int64)], axis=0) for i in range(3))
    else:
        q, k, v = (b.op("Slice", [qkv, b.const(f"s{i}", [i * D], np.int64), b.const(f"e{i}", [(i + 1) * D], np.int64),
                                  b.const("axis", [-1], np.int64)]) for i in range(3))
    probs = b.op("Softmax", [b.op("MatMul", [q, b.op("Transpose", [k], perm=[0, 2, 1])])], axis=-1)
    return b.linear(b.op("MatMul", [probs, v]), f"{name}.out_proj")


@pytest.mark.parametrize("split", ["gather", "slice"])
def test_packed_in_proj_is_q_with_its_parts_and_q_channels(split):
    from qvla_compiler.ir.attention_sites import packed_q_channels

    b = _Builder()
    x = b.input("x", ["B", 4, D])
    layers = {layer.name: layer for layer in find_layer_roles(b.model(b.op("Add", [x, _packed_attention(b, x, "attn", split)])))}
    packed = layers["attn.in_proj"]
    assert (packed.role, packed.parts, layers["attn.out_proj"].role) == ("q", ("q", "k", "v"), "o")
    assert (packed.rule, layers["attn.out_proj"].rule) == ("packed", "attention-o")
    assert packed_q_channels(packed) == D  # ATM scales the Q columns alone


def test_interleaved_packed_qkv_has_no_leading_q_block():
    """GPT-NeoX's query_key_value: heads-major (.., H, 3 * d), q = [..., :d] of each head."""
    from qvla_compiler.ir.attention_sites import packed_q_channels

    b = _Builder()
    x = b.input("x", ["B", 4, D])
    heads = b.op("Reshape", [b.linear(x, "qkv", n=3 * D), b.const("hs", [0, 0, 2, 3 * D // 2], np.int64)])
    q, k, v = (b.op("Slice", [heads, b.const(f"s{i}", [i * D // 2], np.int64), b.const(f"e{i}", [(i + 1) * D // 2], np.int64),
                              b.const("axis", [-1], np.int64)]) for i in range(3))
    probs = b.op("Softmax", [b.op("MatMul", [q, b.op("Transpose", [k], perm=[0, 1, 3, 2])])], axis=-1)
    merged = b.op("Reshape", [b.op("MatMul", [probs, v]), b.const("ms", [0, 0, D], np.int64)])
    layers = {l.name: l for l in find_layer_roles(b.model(b.linear(merged, "dense")))}
    assert layers["qkv"].parts == ("q", "k", "v") and packed_q_channels(layers["qkv"]) is None


def test_distinct_weights_under_one_module_name_are_told_apart_by_part():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    out = b.op("Add", [x, _packed_attention(b, x, "attn", "gather")])
    for node in b.graph:
        if node.name in ("attn.in_proj", "attn.out_proj"):
            node.name = f"/attn/{node.op_type}"  # the legacy exporter's scope: one module for both
    assert sorted(_roles(find_layer_roles(b.model(out))).items()) == [("attn.o", "o"), ("attn.qkv", "q")]


def test_two_mlp_weights_under_one_module_name_are_numbered_by_first_use():
    b = _Builder()
    x = b.input("x", ["B", 4, D])
    out = b.op("Add", [x, _mlp_branch(b, x, "")])
    for node in b.graph:
        if node.name in ("fc1", "fc2"):
            node.name = "/head/MatMul"
    assert sorted(_roles(find_layer_roles(b.model(out)))) == ["head.mlp.0", "head.mlp.1"]
