"""qvla_compiler.ir.fused_attention: the probe expansion of one attention node equals the node in ONNX
Runtime; the probe hook leaves the model alone; opsets 22-23 load; a missing ORT kernel is one line."""

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
import pytest
from onnx import TensorProto as TP
from onnx import helper

from qvla_compiler.core import probes
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.model_io import load_model
from qvla_compiler.ir import fused_attention

B, S, L, H, KV, D = 2, 5, 5, 4, 2, 8


def _single_node(op, inputs, attrs, outputs=1, domain="", qk=False):
    """One attention node over graph inputs: inputs = [(name, array or None)], in the op's order;
    `qk` adds ORT's qk_matmul_output (mode 2: the softmax input) as output "qk"."""
    names, values, feeds = [], [], {}
    for name, array in inputs:
        names.append(name if array is not None else "")
        if array is not None:
            feeds[name] = array
            values.append(helper.make_tensor_value_info(name, helper.np_dtype_to_tensor_dtype(array.dtype),
                                                        list(array.shape)))
    while names and not names[-1]:
        names.pop()
    outs = ["Y", "present_key", "present_value"][:outputs]
    if qk:
        outs, attrs = ["Y", "", "", "qk"], dict(attrs, qk_matmul_output_mode=2)
    node = helper.make_node(op, names, outs, name="attention", domain=domain, **attrs)
    opsets = [helper.make_opsetid("", 23 if not domain else 17)] + ([helper.make_opsetid(domain, 1)] if domain else [])
    graph = helper.make_graph([node], "g", values, [helper.make_tensor_value_info(o, TP.FLOAT, None) for o in outs if o])
    return ir.from_proto(helper.make_model(graph, opset_imports=opsets, ir_version=10)), feeds


def _expanded_vs_ort(model, feeds):
    """(max relative |Y_expanded - Y|, logits, ORT's own softmax input "qk" if the node outputs it)."""
    node = next(n for n in model.graph if fused_attention.is_fused_attention(n))
    ex = fused_attention.expand(model.graph, fused_attention.describe(node), "logits", with_output=True)
    ex.output.name = "Y_expanded"
    model.graph.outputs.extend([ex.logits, ex.output])
    session = ort.InferenceSession(ir.serde.serialize_model(model).SerializeToString(), providers=["CPUExecutionProvider"])
    got = dict(zip([o.name for o in session.get_outputs()], session.run(None, feeds)))
    y, y_exp = got["Y"], got["Y_expanded"]
    return float(np.abs(y - y_exp).max() / np.abs(y).max()), got["logits"], got.get("qk")


def _r(*shape, seed=[0]):
    seed[0] += 1
    return np.random.default_rng(seed[0]).standard_normal(shape).astype(np.float32)


def _bool_mask(*shape):
    m = np.random.default_rng(7).random(shape) > 0.3
    m[..., 0] = True
    return m


ONNX_CASES = {
    "4d": ({}, [(B, H, S, D), (B, H, L, D), (B, H, L, D)], None),
    "4d-gqa": ({}, [(B, H, S, D), (B, KV, L, D), (B, KV, L, D)], None),
    "3d": (dict(q_num_heads=H, kv_num_heads=H), [(B, S, H * D), (B, L, H * D), (B, L, H * D)], None),
    "3d-gqa-scale": (dict(q_num_heads=H, kv_num_heads=KV, scale=0.3), [(B, S, H * D), (B, L, KV * D), (B, L, KV * D)], None),
    "causal": (dict(is_causal=1), [(B, H, S, D), (B, H, L, D), (B, H, L, D)], None),
    "float-mask": ({}, [(B, H, S, D), (B, H, L, D), (B, H, L, D)], "float"),
    "bool-mask-causal": (dict(is_causal=1), [(B, H, S, D), (B, H, L, D), (B, H, L, D)], "bool"),
    "softcap": (dict(softcap=2.0), [(B, H, S, D), (B, H, L, D), (B, H, L, D)], None),
    "cross": ({}, [(B, H, S, D), (B, H, 7, D), (B, H, 7, D)], None),
    "v-head-size": ({}, [(B, H, S, D), (B, H, L, D), (B, H, L, 6)], None),
}


@pytest.mark.parametrize("case", list(ONNX_CASES))
def test_onnx_attention_expansion_equals_the_op(case):
    attrs, shapes, mask = ONNX_CASES[case]
    arrays = [_r(*s) for s in shapes]
    inputs = list(zip("QKV", arrays))
    if mask == "float":
        inputs.append(("mask", np.where(_bool_mask(S, shapes[1][-2]), 0.0, -1e9).astype(np.float32)))
    elif mask == "bool":
        inputs.append(("mask", _bool_mask(B, 1, S, shapes[1][-2])))
    model, feeds = _single_node("Attention", inputs, attrs, qk=True)
    err, logits, qk = _expanded_vs_ort(model, feeds)
    assert err < 1e-5
    assert logits.shape == (B, H, S, shapes[1][-2])  # query heads on axis 1, GQA included
    keep = np.isfinite(logits) & (logits > -1e4)  # ORT writes masked logits its own way
    assert np.abs(logits[keep] - qk[keep]).max() <= 1e-5 * np.abs(qk[keep]).max()


@pytest.mark.parametrize("three_d,causal", [(False, False), (False, True), (True, True)])
def test_onnx_attention_with_past_cache_expansion_equals_the_op(three_d, causal):
    attrs = dict(is_causal=int(causal)) | (dict(q_num_heads=H, kv_num_heads=KV) if three_d else {})
    q, k, v = ((_r(B, S, H * D), _r(B, L, KV * D), _r(B, L, KV * D)) if three_d
               else (_r(B, H, S, D), _r(B, KV, L, D), _r(B, KV, L, D)))
    model, feeds = _single_node("Attention", [("Q", q), ("K", k), ("V", v), ("mask", None),
                                              ("past_key", _r(B, KV, 3, D)), ("past_value", _r(B, KV, 3, D))], attrs, outputs=3)
    err, logits, _ = _expanded_vs_ort(model, feeds)
    assert err < 1e-5 and logits.shape == (B, H, S, L + 3)


def test_onnx_attention_expansion_with_symbolic_head_counts():
    model, feeds = _single_node("Attention", [("Q", _r(B, H, S, D)), ("K", _r(B, KV, L, D)), ("V", _r(B, KV, L, D))], {})
    for value in model.graph.inputs:  # heads unknown statically: GQA's group found at run time
        value.shape = ir.Shape(["b", "h", "s", "d"])
    assert _expanded_vs_ort(model, feeds)[0] < 1e-5


def _seqlens(lengths):
    return [("past_key", None), ("past_value", None), ("seqlens_k", np.asarray(lengths, np.int32) - 1),
            ("total_sequence_length", np.array(S, np.int32))]


MS_CASES = {
    "mha": ("MultiHeadAttention", [("q", (B, S, H * D)), ("k", (B, L, H * D)), ("v", (B, L, H * D))], dict(num_heads=H), 1),
    "mha-cross-4d-kv": ("MultiHeadAttention", [("q", (B, S, H * D)), ("k", (B, H, 7, D)), ("v", (B, H, 7, D))],
                        dict(num_heads=H), 1),
    "mha-bias-unidirectional": ("MultiHeadAttention", [("q", (B, S, H * D)), ("k", (B, L, H * D)), ("v", (B, L, H * D)),
                                                       ("bias", (3 * H * D,))], dict(num_heads=H, unidirectional=1), 1),
    "mha-attention-bias-scale": ("MultiHeadAttention", [("q", (B, S, H * D)), ("k", (B, L, H * D)), ("v", (B, L, H * D)),
                                                        ("bias", None), ("kpm", None), ("ab", (1, H, S, L))],
                                 dict(num_heads=H, scale=0.2), 1),
    "mha-past": ("MultiHeadAttention", [("q", (B, S, H * D)), ("k", (B, L, H * D)), ("v", (B, L, H * D)), ("bias", None),
                                        ("kpm", None), ("ab", None), ("pk", (B, H, 3, D)), ("pv", (B, H, 3, D))],
                 dict(num_heads=H), 3),
    "gqa": ("GroupQueryAttention", [("q", (B, S, H * D)), ("k", (B, S, KV * D)), ("v", (B, S, KV * D))],
            dict(num_heads=H, kv_num_heads=KV), 3),
    "gqa-packed-softcap": ("GroupQueryAttention", [("q", (B, S, (H + 2 * KV) * D)), ("k", None), ("v", None)],
                           dict(num_heads=H, kv_num_heads=KV, softcap=3.0, scale=0.25), 3),
}


@pytest.mark.parametrize("case", list(MS_CASES))
def test_microsoft_attention_expansion_equals_the_op(case):
    op, spec, attrs, outputs = MS_CASES[case]
    inputs = [(n, _r(*s) if s is not None else None) for n, s in spec]
    if op == "GroupQueryAttention":
        inputs += _seqlens([S, S - 2] if "packed" in case else [S, S])  # the second row padded
    model, feeds = _single_node(op, inputs, attrs, outputs=outputs, domain="com.microsoft")
    err, logits, _ = _expanded_vs_ort(model, feeds)
    assert err < 1e-5 and logits.shape[:2] == (B, H)


def test_forms_without_an_expansion_are_named():
    cases = [
        ("MultiHeadAttention", [("q", (B, S, H, 3, D))], dict(num_heads=H), "packed QKV/KV"),
        ("MultiHeadAttention", [("q", (B, S, H * D)), ("k", (B, L, H * D)), ("v", (B, L, H * D)), ("b", None),
                                ("kpm", (B, L))], dict(num_heads=H), "key_padding_mask"),
        ("GroupQueryAttention", [("q", (B, S, H * D)), ("k", (B, S, KV * D)), ("v", (B, S, KV * D))],
         dict(num_heads=H, kv_num_heads=KV, do_rotary=1), "do_rotary"),
        ("Attention", [("x", (B, S, H * D)), ("w", (H * D, 3 * H * D))], dict(num_heads=H), "inside the op"),
    ]
    for op, spec, attrs, why in cases:
        model, _ = _single_node(op, [(n, _r(*s) if s else None) for n, s in spec], attrs, domain="com.microsoft")
        fa = fused_attention.describe(model.graph.node("attention"))
        assert why in fused_attention.why_not_expandable(fa)
        with pytest.raises(ValueError, match=why):
            fused_attention.expand(model.graph, fa, "logits")


def test_describe_reads_the_parts():
    model, _ = _single_node("Attention", [("Q", _r(B, S, H * D)), ("K", _r(B, L, KV * D)), ("V", _r(B, L, KV * D)),
                                          ("mask", None), ("pk", _r(B, KV, 3, D)), ("pv", _r(B, KV, 3, D))],
                            dict(q_num_heads=H, kv_num_heads=KV), outputs=3)
    fa = fused_attention.describe(model.graph.node("attention"))
    assert (fa.kind, fa.q_heads, fa.kv_heads, fa.three_d, fa.value_split, fa.packed) == ("onnx", H, KV, True, True, False)
    assert [v.name for v in fa.k_sides] == ["K", "pk"] and [v.name for v in fa.v_sides] == ["V", "pv"]
    assert fa.present_value is model.graph.outputs[2]  # read: a graph output
    assert fused_attention.describe(model.graph.node("attention").inputs[0].producer()) is None


def test_probe_hook_expands_a_clone_only():
    """The logits exist in the probe session; the model keeps its one Attention node."""
    from fused_attention_testing import feeds_for, fused_attention_graph
    from qvla_compiler.ir.attention_sites import find_sites

    model, layers = fused_attention_graph("onnx-4d", causal=True)
    sites = find_sites(list(layers.values()))
    before = [(n.op_type, [v.name for v in n.outputs]) for n in model.graph]
    feeds = feeds_for(model)
    seen = []
    probes.run_with_probes(model, ["ctx/qvla_logits"], CalibrationBuffer(feeds), 3, seen.append, prepare=sites.expand_fused)
    assert seen[0]["ctx/qvla_logits"].shape == (3, 2, 5, 5)
    assert [(n.op_type, [v.name for v in n.outputs]) for n in model.graph] == before


@pytest.mark.parametrize("opset,ok", [(22, True), (23, True), (24, False)])
def test_opsets_22_and_23_load(tmp_path, opset, ok):
    from ir_testing import linear_graph

    model, _ = linear_graph(opset=opset)
    path = tmp_path / "m.onnx"
    ir.save(model, path)
    if ok:
        assert load_model(path).opset_imports[""] == opset
    else:
        with pytest.raises(QvlaInputError, match="qvla supports opsets 17-23"):
            load_model(path)


def test_an_op_onnx_runtime_cannot_run_is_one_line_naming_it():
    """ImageDecoder (opset 20) is a valid ONNX op ORT 1.32's CPU provider has no kernel for."""
    graph = helper.make_graph([helper.make_node("ImageDecoder", ["x"], ["y"], name="decode")], "g",
                              [helper.make_tensor_value_info("x", TP.UINT8, ["N"])],
                              [helper.make_tensor_value_info("y", TP.UINT8, ["H", "W", 3])])
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 23)], ir_version=10))
    onnx.checker.check_model(ir.serde.serialize_model(model))
    with pytest.raises(QvlaInputError) as info:
        probes.make_session(model)
    message = str(info.value)
    assert "no CPU kernel for ImageDecoder (opset 20) as node decode uses it" in message and "\n" not in message
