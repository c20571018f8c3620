"""The tiny VLAs written the way current VLA code writes them (F.scaled_dot_product_attention,
F.rms_norm), exported by torch's dynamo exporter at opset 23: it emits the ONNX Attention and
RMSNormalization ops. Roles must match the module paths, and a W4A8 compile must put every
selected linear on an integer kernel with the Attention nodes as they were.

GR00T-style: cross-attention of the DiT over the backbone features, causal float mask in the LLM.
pi0-style: GQA (2 KV heads for 4 query heads), joint prefix attention (the LLM's K/V concatenated
in front of the expert's own), a block-causal float mask.
"""

import hashlib
import json
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import pytest
import tiny_vla
import torch
import torch.nn.functional as F

from qvla_compiler.compiler import compile_model
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.model_io import load_model
from qvla_compiler.passes.find_layer_roles import find_layer_roles
from ir_testing import run_ort


class SdpaAttention(tiny_vla.Attention):
    """tiny_vla.Attention with the scores/softmax/PV written as one scaled_dot_product_attention."""

    def forward(self, x, ctx=None, kv=None, mask=None, rope=None, prefix_kv=None, kv_only=False):
        if kv is None:
            src = x if ctx is None else ctx
            k = self.split(self.k_proj(src), self.kv_heads)
            v = self.split(self.v_proj(src), self.kv_heads)
            if rope is not None:
                k = tiny_vla.apply_rope(k, *rope)
            kv = (k, v)
        if kv_only:
            return kv
        q = self.split(self.q_proj(x), self.heads)
        if rope is not None:
            q = tiny_vla.apply_rope(q, *rope)
        k, v = kv
        if prefix_kv is not None:
            k, v = torch.cat([prefix_kv[0], k], dim=2), torch.cat([prefix_kv[1], v], dim=2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=self.kv_heads < self.heads)
        return self.o_proj(out.transpose(1, 2).flatten(2)), kv


class RmsNormOp(tiny_vla.RMSNorm):
    def forward(self, x):
        return F.rms_norm(x, (x.shape[-1],), self.weight, self.eps)


def sdpa_model(kind: str) -> torch.nn.Module:
    model = tiny_vla.MODELS[kind]()
    for module in model.modules():
        if type(module) is tiny_vla.Attention:
            module.__class__ = SdpaAttention
        elif type(module) is tiny_vla.RMSNorm:
            module.__class__ = RmsNormOp
    return model


@pytest.fixture(scope="module")
def sdpa_export(request, tmp_path_factory):
    """kind -> Path of the opset-23 dynamo export, cached like conftest's tiny_vla_export."""
    cache = getattr(request.config, "cache", None)
    root = Path(cache.mkdir("tiny_vla_sdpa")) if cache is not None else tmp_path_factory.mktemp("tiny_vla_sdpa")
    import onnxscript

    def export(kind: str) -> Path:
        key = json.dumps([kind, torch.__version__, onnxscript.__version__,
                          hashlib.sha256(Path(tiny_vla.__file__).read_bytes()).hexdigest(),
                          hashlib.sha256(Path(__file__).read_bytes()).hexdigest()])
        path = root / f"{kind}-sdpa-op23-{hashlib.sha256(key.encode()).hexdigest()[:12]}.onnx"
        if not path.exists():
            tiny_vla.export(sdpa_model(kind), path, dynamo=True, opset=23)
        return path

    return export


@pytest.mark.parametrize("kind", ["gr00t", "pi0"])
def test_opset23_export_roles_match_module_paths(sdpa_export, kind):
    model = ir.load(sdpa_export(kind))
    ops = Counter(n.op_type for n in model.graph)
    assert model.opset_imports[""] == 23 and ops["Attention"] > 0 and ops["RMSNormalization"] > 0
    assert ops["Softmax"] == 0  # every attention is the one node
    layers = find_layer_roles(model)
    paths = [tiny_vla.module_path_of(layer.node) for layer in layers]
    assert set(paths) == tiny_vla.live_linear_paths(sdpa_model(kind))
    wrong = [(p, layer.role, layer.region, tiny_vla.true_role_region(p)) for p, layer in zip(paths, layers)
             if (layer.role, layer.region) != tiny_vla.true_role_region(p)]
    assert not wrong
    if kind == "pi0":  # the LLM prefix K/V the expert attends to stay llm
        assert {(l.role, l.region) for p, l in zip(paths, layers) if p.startswith("llm.layers.1.")} == {("k", "llm"), ("v", "llm")}


@pytest.mark.parametrize("kind,bits", [("gr00t", "w4a8"), ("pi0", "w4a8"), ("gr00t", "w8a8")])
def test_opset23_export_compiles_onto_integer_kernels(sdpa_export, kind, bits):
    path = sdpa_export(kind)
    buffer = CalibrationBuffer(tiny_vla.make_inputs(path, batch=16, seed=1))
    source = load_model(path)
    attention_before = sum(n.op_type == "Attention" for n in source.graph)
    result = compile_model(source, buffer, QuantConfig(bits=bits))
    onnx.checker.check_model(ir.serde.serialize_model(result.model))
    report = result.report
    census = report["census"]
    print(kind, bits, "census", census)
    assert census["selected"] == census["on_integer_kernel"] > 0 and not result.left_float
    graph = result.model.graph
    assert sum(n.op_type == "Attention" for n in graph) == attention_before  # untouched: no expansion left behind
    assert not any("qvla" in (v.name or "") for n in graph for v in n.outputs)
    # ATM measured the action head's logits through the probe expansion
    action_q = {l["name"] for l in report["layers"] if l["region"] == "action" and l["role"] == "q"}
    assert action_q and set(report["logit_std"]) == action_q and set(report["atm"]) == action_q
    assert "atm_skipped" not in report
    assert set(report["ohb"]) == {l["name"] for l in report["layers"] if l["region"] == "action" and l["role"] == "o"}
    ref = run_ort(load_model(path), buffer.arrays)[0]
    y = run_ort(result.model, buffer.arrays, optimize=True)[0]
    assert float(np.abs(y - ref).mean() / np.abs(ref).mean()) < (0.02 if bits == "w8a8" else 0.15)
    if bits == "w8a8":  # head rotation through the Attention op, sized by its 8-wide heads
        llm_o = [l["name"] for l in report["layers"] if l["region"] == "llm" and l["role"] == "o"]
        assert llm_o and all(report["transforms"][n]["rotated"] and report["transforms"][n]["rotate_block"] == 8
                             for n in llm_o)
