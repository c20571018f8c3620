import numpy as np

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.attention_sites import Sites
from qvla_compiler.ir.results import AttentionSites, Coverage
from qvla_compiler.passes.check_coverage import (CheckCoverage, atm_gaps, coverage_note, coverage_section,
                                                 find_coverage_gaps)
from qvla_compiler.passes.find_layer_roles import find_layer_roles
from ir_testing import attention_graph, block_model, compile_results

def _gaps(model):
    return {gap.kind: gap for gap in find_coverage_gaps(model, find_layer_roles(model))}


def test_a_clean_block_and_its_lm_head_have_no_gap():
    model = block_model()
    layers = find_layer_roles(model)
    assert {l.name: (l.role, l.region) for l in layers} == {
        "q_proj": ("q", "llm"), "k_proj": ("k", "llm"), "v_proj": ("v", "llm"), "o_proj": ("o", "llm"),
        "fc1": ("mlp", "llm"), "fc2": ("mlp", "llm"), "lm_head": ("other", "llm")}  # lm_head: expected `other`
    assert find_coverage_gaps(model, layers) == []


def test_a_block_whose_mlp_is_not_found_names_it():
    model = block_model(act="Sin")  # Sin is no activation the MLP finder knows: fc1/fc2 stay `other`
    gaps = find_coverage_gaps(model, find_layer_roles(model))
    assert {g.kind for g in gaps} == {"mlp_missing", "unclassified_linear"}
    assert any("llm: 1 attention block(s), 0 mlp linear(s)" in g.reason for g in gaps)
    named = [n for g in gaps if g.kind == "unclassified_linear" for n in g.linears]
    assert sorted(named) == ["fc1", "fc2"]  # not lm_head


def test_an_other_by_role_override_is_no_gap():
    model = block_model()
    layers = find_layer_roles(model, [("fc*", "other")])  # the user keeps the MLP out of the roles
    assert {g.kind for g in find_coverage_gaps(model, layers)} == {"mlp_missing"}


def test_an_attention_whose_k_is_not_a_linear_is_incomplete():
    gap = _gaps(block_model(k_op="Sin"))["attention_incomplete"]
    assert gap.linears == ("q_proj", "v_proj", "o_proj") and "the k side is computed by Sin" in gap.reason


def test_a_k_from_a_graph_input_is_no_gap():
    model = block_model(k_op="input")  # a cache fed from outside: no k linear to find
    layers = find_layer_roles(model)
    assert "k_proj" not in {l.name for l in layers} and find_coverage_gaps(model, layers) == []


def test_a_matmul_in_a_loop_body_is_a_gap():
    gap = _gaps(block_model(loop=True))["subgraph_linears"]
    assert gap.linears == ("refine/body_fc",) and "1 in the body of Loop refine" in gap.reason
    assert coverage_note(gap.as_dict()).endswith(": refine/body_fc")


def test_the_pass_stores_the_gaps_and_changes_nothing():
    model = block_model(act="Sin")
    results = compile_results(QuantConfig(bits="w4a16"), layers=find_layer_roles(model), select=False)
    before = [n.op_type for n in model.graph]
    assert not CheckCoverage(results)(model).modified
    assert [n.op_type for n in model.graph] == before
    assert {g.kind for g in results[Coverage].gaps} == {"mlp_missing", "unclassified_linear"}
    section = coverage_section(results)
    assert not section["ok"] and section["roles_other"] == 3 and section["roles_other_by_region"] == {"llm": 3}
    assert {"kind", "linears", "reason", "sites"} == set(section["gaps"][0])


def test_atm_gap_for_an_action_q_projection_without_a_temperature():
    model, layers = attention_graph()  # linears of region action
    q = layers["q"]
    buffer = CalibrationBuffer({"x": np.zeros((2, 3, 16), np.float32)})
    results = compile_results(QuantConfig(bits="w4a8"), buffer, layers.values())
    results.put(AttentionSites(Sites({}, {}, {}, {}, skipped={q.name: "the op's form is not expanded"})))
    [gap] = atm_gaps(results)
    assert (gap.kind, gap.linears) == ("atm_skipped", ("q_proj",)) and "not expanded" in gap.reason
    results.put(AttentionSites(Sites({q.weight_key: q}, {}, {}, {})))  # a temperature folded: no gap
    assert atm_gaps(results) == []
    results = compile_results(QuantConfig(bits="w4a8", atm=False), buffer, layers.values())
    results.put(AttentionSites(Sites({}, {}, {}, {})))
    assert atm_gaps(results) == []  # ATM off: nothing was to be folded


def test_an_other_linear_writing_the_stream_is_flagged():
    model = block_model()
    layers = find_layer_roles(model)
    fc2 = next(l for l in layers if l.name == "fc2")
    fc2.role = "other"  # as if the finder had missed the down projection alone
    kinds = {g.kind: g for g in find_coverage_gaps(model, layers)}
    assert kinds["unclassified_linear"].linears == ("fc2",)
    assert "output added onto a residual stream" in kinds["unclassified_linear"].reason


def test_expert_weights_picked_per_token_are_a_gap_and_the_router_is_not():
    """Mixture of experts as transformers writes it: expert weights (E, K, N) gathered by the
    router's choice, then a MatMul of activations and gathered weights: no linear, left float."""
    import onnx_ir as ir
    from onnx import TensorProto, helper, numpy_helper

    d, rng = 8, np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal(s).astype(np.float32), n)
             for n, s in (("emb", (16, d)), ("Wr", (d, 4)), ("experts", (4, d, d)))]
    inits.append(numpy_helper.from_array(np.array([-1], np.int64), "axis"))
    nodes = [helper.make_node("Gather", ["emb", "ids"], ["h"]), helper.make_node("MatMul", ["h", "Wr"], ["router"], name="router"),
             helper.make_node("ArgMax", ["router"], ["pick"], axis=-1, keepdims=0),
             helper.make_node("Gather", ["experts", "pick"], ["w"], axis=0),
             helper.make_node("Unsqueeze", ["h", "axis"], ["h4"]),
             helper.make_node("MatMul", ["h4", "w"], ["y"], name="expert_matmul")]
    graph = helper.make_graph(nodes, "moe", [helper.make_tensor_value_info("ids", TensorProto.INT64, ["B", "T"])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    model = ir.from_proto(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=10))
    layers = [l for l in find_layer_roles(model, [("router", "other")])]
    gaps = find_coverage_gaps(model, layers)
    assert [(g.kind, g.linears) for g in gaps] == [("weights_not_linear", ("expert_matmul",))]
    assert "llm: a weight read through Gather" in gaps[0].reason
