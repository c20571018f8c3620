"""find_layer_roles on real torch exports of the tiny VLAs: every linear's (role, region) must equal
the ground truth from its module path (the names are the oracle here, never in the pass)."""

import numpy as np
import onnx_ir as ir
import onnxruntime as ort
import pytest
import tiny_vla
import torch

from qvla_compiler.passes.find_layer_roles import find_layer_roles

# (model, dynamo, opset, optimize, model kwargs); the four opset-18 exports come first.
EXPORTS = [
    ("gr00t", True, 18, True, {}),
    ("gr00t", False, 18, True, {}),
    ("pi0", True, 18, True, {}),
    ("pi0", False, 18, True, {}),
    ("gr00t", False, 17, True, {}),
    ("gr00t", False, 20, True, {}),  # Gelu op instead of the Erf/Tanh pattern
    ("pi0", False, 17, True, {}),
    ("gr00t", False, 19, True, {"precompute_cross_kv": True}),
    ("pi0", False, 20, True, {"adarms": True}),  # pi0.5: adaRMSNorm Gemms, gated residuals
]
# dynamo exports cost 10-20 s each on a shared machine: the extra ones are slow tests.
# (dynamo cannot produce opset 17: it falls back to 18.)
SLOW_EXPORTS = [
    ("gr00t", True, 20, True, {}),
    ("gr00t", True, 18, False, {}),  # unoptimized: one Transpose per weight use
    ("gr00t", True, 18, True, {"precompute_cross_kv": True}),
    ("pi0", True, 18, True, {"adarms": True}),
]
CASES = [pytest.param(*e, id=f"{e[0]}-{'dynamo' if e[1] else 'legacy'}-op{e[2]}{'' if e[3] else '-noopt'}"
                      + "".join(f"-{k}" for k in e[4])) for e in EXPORTS]
CASES += [pytest.param(*e, id=f"{e[0]}-dynamo-op{e[2]}{'' if e[3] else '-noopt'}" + "".join(f"-{k}" for k in e[4]),
                       marks=pytest.mark.slow) for e in SLOW_EXPORTS]
ATTENTION = ("q", "k", "v", "o")


@pytest.mark.parametrize("kind,dynamo,opset,optimize,kwargs", CASES)
def test_roles_regions_and_steps_match_module_paths(tiny_vla_export, kind, dynamo, opset, optimize, kwargs):
    path = tiny_vla_export(kind, dynamo=dynamo, opset=opset, optimize=optimize, **kwargs)
    model = ir.load(path)
    assert model.opset_imports[""] == opset
    layers = find_layer_roles(model)
    paths = [tiny_vla.module_path_of(layer.node) for layer in layers]
    torch_model = tiny_vla.MODELS[kind](**kwargs)
    # every live nn.Linear is found as a linear (no more, no fewer)
    assert set(paths) == tiny_vla.live_linear_paths(torch_model)
    wrong = [(p, layer.role, layer.region, tiny_vla.true_role_region(p)) for p, layer in zip(paths, layers)
             if (layer.role, layer.region) != tiny_vla.true_role_region(p)]
    assert not wrong
    # each denoising step has its own copy of every action linear, except cross-attention K/V
    # (noise-free): computed once (step None) or, without CSE, once per step like the rest
    steps = torch_model.cfg.num_steps
    action = [(p, layer) for p, layer in zip(paths, layers) if layer.region == "action"]
    cross = {f"action_head.dit.blocks.{i}.attn.{r}_proj" for i in range(0, torch_model.cfg.expert_blocks, 2)
             for r in "kv"} if kind == "gr00t" else set()
    per_step = {p for p, _ in action} - cross
    for step in range(steps):
        assert sorted(p for p, layer in action if layer.step == step and p not in cross) == sorted(per_step)
    assert all(layer.step is not None for p, layer in action if p not in cross)
    for p in cross:
        assert [layer.step for q, layer in action if q == p] in ([None], list(range(steps))), p
    if kwargs.get("precompute_cross_kv"):
        assert all(layer.step is None for p, layer in action if p in cross)
    # every DiT / expert attention projection is there
    expected = {p for p in tiny_vla.live_linear_paths(torch_model)
                if tiny_vla.true_role_region(p) in {(r, "action") for r in ATTENTION}}
    assert {p for p, layer in action if layer.role in ATTENTION} == expected
    if kind == "pi0":  # the LLM prefix K/V the expert attends to stay llm
        last = torch_model.cfg.llm_layers - 1
        assert {(layer.role, layer.region) for p, layer in zip(paths, layers) if p.startswith(f"llm.layers.{last}.")} \
            == {("k", "llm"), ("v", "llm")}


@pytest.mark.parametrize("kind,dynamo", [("gr00t", True), ("gr00t", False), ("pi0", True), ("pi0", False)])
def test_export_matches_torch_at_another_batch_size(tiny_vla_export, kind, dynamo):
    path = tiny_vla_export(kind, dynamo=dynamo)
    inputs = tiny_vla.make_inputs(path, batch=3, seed=1)  # exported at batch 2: the batch axis is dynamic
    with torch.no_grad():
        expected = tiny_vla.MODELS[kind]()(*(torch.from_numpy(v) for v in inputs.values())).numpy()
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, inputs)[0]
    assert got.shape == expected.shape == (3, 4, 6)
    assert np.abs(got - expected).max() <= 1e-5 * np.abs(expected).max()
