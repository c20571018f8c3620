"""Module inventory: the ground truth the compile report is checked against.

Each linear's module path comes from the exporter's `pkg.torch.onnx.name_scopes` (never used by the
compiler's role finding) and maps to the role/region the module has in its policy."""

from __future__ import annotations

import ast
from pathlib import Path

import onnx

_ATTN_LEAF = {"q_proj": "q", "k_proj": "k", "v_proj": "v", "o_proj": "o", "out_proj": "o",
              "to_q": "q", "to_k": "k", "to_v": "v", "to_out.0": "o"}


def module_paths(model_path: Path) -> dict[str, str]:
    """ONNX node name -> module path of every MatMul/Gemm, from the dynamo exporter's
    pkg.torch.onnx.name_scopes (the innermost scope is the op; the one above it the module)."""
    model = onnx.load(str(model_path), load_external_data=False)
    paths = {}
    for node in model.graph.node:
        if node.op_type not in ("MatMul", "Gemm"):
            continue
        props = {p.key: p.value for p in node.metadata_props}
        scopes = [s for s in ast.literal_eval(props.get("pkg.torch.onnx.name_scopes", "[]")) if s]
        if len(scopes) >= 2:
            paths[node.name] = scopes[-2]
    return paths


def _strip(path: str) -> str:
    """The wrapper adds a leading `model.`; LeRobot's own module path starts after it."""
    return path[len("model."):] if path.startswith("model.") else path


def expected_pi(path: str, kind: str) -> tuple[str, str]:
    """(role, region) of a pi0/pi0.5 linear at module `path`."""
    p = _strip(path)
    leaf = p.rsplit(".", 1)[-1]
    if ".vision_tower." in p or ".multi_modal_projector" in p:
        return ("mlp" if leaf in ("fc1", "fc2") else _ATTN_LEAF.get(leaf, "other")), "vision"
    for stack, region in ((".gemma_expert.", "action"), (".language_model.", "llm")):
        if stack in p:
            if p.endswith(".dense") and "layernorm" in p or p.endswith("norm.dense"):
                return "other", "io"  # adaRMS modulation of the time embedding (pi0.5)
            if ".self_attn." in p:
                return _ATTN_LEAF[leaf], region
            if ".mlp." in p:
                return "mlp", region
    if leaf in ("action_in_proj", "action_out_proj"):
        return "other", "action"
    if leaf in ("action_time_mlp_in", "action_time_mlp_out"):  # pi0: mixes the noisy action with time
        return "other", "action"
    if leaf in ("state_proj", "time_mlp_in", "time_mlp_out"):
        return "other", "io"
    return "other", "unknown"


def expected_smolvla(path: str) -> tuple[str, str]:
    """(role, region) of a SmolVLA linear at module `path`."""
    p = _strip(path)
    leaf = p.rsplit(".", 1)[-1]
    if ".vision_model." in p or ".connector." in p:
        return ("mlp" if leaf in ("fc1", "fc2") else _ATTN_LEAF.get(leaf, "other")), "vision"
    for stack, region in ("lm_expert.", "action"), (".text_model.", "llm"):
        if stack in p:
            if ".self_attn." in p:
                return _ATTN_LEAF[leaf], region
            if ".mlp." in p:
                return "mlp", region
    if leaf in ("action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out"):
        return "other", "action"
    if leaf == "state_proj":
        return "other", "io"
    return "other", "unknown"


def expected_groot(path: str) -> tuple[str, str]:
    """(role, region) of a GR00T N1.5 linear at module `path`. The action head's vl_self_attention
    runs once per observation on the backbone's features (no noise, no time): a backbone transformer,
    so `llm`; the DiT's blocks are `action`, their cross-attention K/V included."""
    p = _strip(path)
    leaf = p.rsplit(".", 1)[-1]
    attn_leaf = "to_out.0" if p.endswith("to_out.0") else leaf
    if ".vision_model." in p or ".mlp1." in p:
        return ("mlp" if leaf in ("fc1", "fc2") else _ATTN_LEAF.get(leaf, "other")), "vision"
    if ".language_model." in p:
        if ".self_attn." in p:
            return _ATTN_LEAF[leaf], "llm"
        if ".mlp." in p:
            return "mlp", "llm"
    for stack, region in (("vl_self_attention.transformer_blocks.", "llm"), ("action_head.model.transformer_blocks.", "action")):
        if stack in p:
            if ".attn1." in p:
                return _ATTN_LEAF[attn_leaf], region
            if ".ff." in p:
                return "mlp", region
            if ".norm1.linear" in p:
                return "other", "io"  # AdaLayerNorm: Linear(silu(time embedding))
    if ".timestep_encoder." in p or p.endswith("proj_out_1"):
        return "other", "io"
    if p.endswith("proj_out_2"):
        return "other", "action"
    return "other", "unknown"


EXPECTED = {"pi0": lambda p: expected_pi(p, "pi0"), "pi05": lambda p: expected_pi(p, "pi05"),
            "smolvla": expected_smolvla, "groot": expected_groot}


def check_report(report: dict, paths: dict[str, str], expected) -> dict:
    """Compare every linear of the report with the inventory. `passed` (the required checks): each
    llm linear and each action mlp is quantized on an integer kernel, each action q/k/v/o is float,
    nothing else is quantized. `roles_match`: every linear's role/region equals the inventory's
    (a q_proj found as `other` still stays float, so it fails only this)."""
    failures, mismatches = [], []
    counts = {"llm_linears": 0, "action_mlp": 0, "action_attn": 0}
    for layer in report["layers"]:
        path = paths.get(layer["node"])
        if path is None:
            failures.append(f"{layer['node']}: no module path in name_scopes")
            continue
        role, region = expected(path)
        if (role, region) != (layer["role"], layer["region"]):
            mismatches.append({"module": _strip(path), "node": layer["node"], "expected": f"{region}/{role}",
                               "found": f"{layer['region']}/{layer['role']}"})
        must_quantize = region == "llm" or (region == "action" and role == "mlp")
        counts["llm_linears"] += region == "llm"
        counts["action_mlp"] += region == "action" and role == "mlp"
        counts["action_attn"] += region == "action" and role in "qkvo"
        name = f"{_strip(path)} [{region}/{role}]"
        if must_quantize and not (layer["quantized"] and layer["on_integer_kernel"]):
            failures.append(f"{name}: expected quantized on an integer kernel, got quantized={layer['quantized']} "
                            f"kernel={layer['kernel']}")
        elif not must_quantize and layer["quantized"]:
            failures.append(f"{name}: expected float, got quantized ({layer['kernel']})")
    return {"passed": not failures, "roles_match": not mismatches, "failures": failures,
            "role_mismatches": mismatches, "inventory": counts}

