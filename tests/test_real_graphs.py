"""LeRobot's pi0, pi0.5, SmolVLA and GR00T N1.5 through export and qvla-compile (bench/real_graphs/).

Slow (minutes per policy) and skipped unless the optional packages are installed:
    pip install -r bench/requirements-real-graphs.txt && pip install --no-deps lerobot==0.4.4

Each case builds the policy offline with random weights at the bench's reduced depth, exports one
graph with the dynamo exporter, checks it against eager PyTorch in ONNX Runtime, compiles it with
the command line and checks the report against the module inventory (name_scopes). Cases the
compiler does not handle yet are strict xfails naming the reason: when a fix lands they XPASS and
fail, so the marker is removed with the fix.
"""

from __future__ import annotations

import importlib
import math
from pathlib import Path

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("transformers")
REPO = Path(__file__).resolve().parents[1]


def _bench(name: str):
    """The module bench.<name> (the repository root is on pytest's pythonpath)."""
    return importlib.import_module(f"bench.{name}")


offline_stubs, policies, inventory, runner = (_bench(f"real_graphs.{m}") for m in
                                              ("offline_stubs", "policies", "inventory", "runner"))

pytestmark = pytest.mark.slow

_reason = offline_stubs.lerobot_available()
if _reason:
    pytest.skip(_reason, allow_module_level=True)

CASES = [
    pytest.param("pi0", "denoise", "w4a8", id="pi0-denoise-w4a8"),
    pytest.param("pi0", "loop", "w8a8", id="pi0-loop-w8a8"),
    pytest.param("pi05", "denoise", "w4a8", id="pi05-denoise-w4a8"),
    pytest.param("pi05", "loop", "w8a8", id="pi05-loop-w8a8"),
    pytest.param("smolvla", "denoise", "w8a8", id="smolvla-denoise-w8a8"),
    pytest.param("smolvla", "loop", "w8a8", id="smolvla-loop-w8a8"),
    pytest.param("groot", "denoise", "w8a8", id="groot-denoise-w8a8"),
]

_models: dict = {}


def _model(name: str):
    """One build per policy for the session (a build takes 10-30 s); the previous one is dropped."""
    if name not in _models:
        _models.clear()
        policy = policies.POLICIES[name]
        _models[name] = policy.build(policy.reduced)
    return _models[name]


@pytest.mark.parametrize("name, graph, bits", CASES)
def test_policy_graph_compiles_with_the_selective_layout(name, graph, bits, tmp_path):
    policy = policies.POLICIES[name]
    entry = runner.run_graph(policy, _model(name), policy.reduced, graph, tmp_path, bits=(bits,))
    assert entry["export"]["vs_eager"]["rel_l2"] < 1e-4, "the exported graph does not match eager PyTorch"
    assert entry["explain"]["returncode"] == 0, entry["explain"]["table"][-3:]
    result = entry["compiles"][bits]
    assert result["returncode"] == 0 and result["via"] == "qvla-compile", result.get("cli_error") or result.get("error")
    check = result["check"]
    inventory = check["inventory"]
    assert inventory["action_mlp"] > 0 and inventory["action_attn"] > 0
    if graph == "loop":
        assert inventory["llm_linears"] > 0
    assert check["passed"], check["failures"]
    assert check["roles_match"], check["role_mismatches"]
    assert result["census"]["selected"] == result["census"]["on_integer_kernel"] > 0
    err = result["vs_float"]["rel_l2"]
    assert math.isfinite(err) and err < 1.0, f"compiled output error {err} vs float"


def test_module_inventory_maps_the_real_module_paths():
    """The ground-truth mapping itself, on module paths as LeRobot names them."""
    pi = inventory.EXPECTED["pi05"]
    assert pi("model.paligemma_with_expert.gemma_expert.model.layers.3.self_attn.q_proj") == ("q", "action")
    assert pi("model.paligemma_with_expert.gemma_expert.model.layers.3.input_layernorm.dense") == ("other", "io")
    assert pi("model.paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj") == ("mlp", "llm")
    assert pi("model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.0.mlp.fc1") == \
        ("mlp", "vision")
    assert pi("model.action_in_proj") == ("other", "action")
    smol = inventory.EXPECTED["smolvla"]
    assert smol("model.vlm_with_expert.lm_expert.layers.1.self_attn.k_proj") == ("k", "action")
    assert smol("model.vlm_with_expert.vlm.model.text_model.layers.1.self_attn.v_proj") == ("v", "llm")
    groot = inventory.EXPECTED["groot"]
    assert groot("model.action_head.model.transformer_blocks.0.attn1.to_out.0") == ("o", "action")
    assert groot("model.action_head.model.transformer_blocks.2.ff.net.0.proj") == ("mlp", "action")
    assert groot("model.action_head.vl_self_attention.transformer_blocks.0.attn1.to_k") == ("k", "llm")
    assert groot("model.backbone.eagle_model.language_model.model.layers.0.self_attn.o_proj") == ("o", "llm")
    assert groot("model.action_head.model.transformer_blocks.0.norm1.linear") == ("other", "io")
