"""Compile real VLA graphs: LeRobot's pi0, pi0.5, SmolVLA and GR00T, built offline with random weights.

For each policy this script
1. builds the LeRobot model from config objects only (no hub, no tokenizer: token ids are fed
   directly), at a reduced depth and small vocabulary, or with the action expert at its default
   size (`--full`, denoise graph only);
2. exports two graphs with the dynamo exporter: the one-step denoise graph (the action head given
   the backbone's prefix K/V or features as inputs) and the full sampling loop (all Euler steps
   unrolled) and checks each against eager PyTorch in ONNX Runtime. The batch axis is dynamic;
   where torch.export specializes it (model code looping over the batch) the graph is exported at
   batch 1, as a deployment would have it, and weights go to external data past 2 GB;
3. runs `qvla-compile --explain`, then compiles at w8a8 and w4a8 with the default layout
   (llm+dit-mlp) on a calibration buffer of random inputs;
4. checks the compile report against the module inventory: each linear's module path is read
   from the node's `pkg.torch.onnx.name_scopes` (ground truth, never used by the compiler's role
   finding) and mapped to the role/region the module has in the policy. Every LLM linear and every
   action-expert MLP linear must be quantized and on an integer kernel; every action-expert
   q/k/v/o must stay float;
5. runs the compiled graph in ONNX Runtime and records the output error against the float graph
   on random inputs, the compile time and the compiler's peak memory (max RSS of the
   `qvla-compile` process).

Results: bench/results/real_graphs.json and bench/results/real_graphs.md.

    nice -n 19 python bench/real_graphs.py --policy pi0 [--full] [--graph denoise|loop|both]

Install (the policies' extra dependencies; never part of the default install):
    pip install -r bench/requirements-real-graphs.txt && pip install --no-deps lerobot==0.4.4

Two pieces of LeRobot's environment cannot be installed here and are supplied by this script:
- pi0/pi0.5 need transformers patched by openpi's `transformers_replace` (a git branch, not on
  PyPI): adaptive RMSNorm with a conditioning Linear (scale, shift, gate), gated residuals, and
  attention that concatenates a prefix K/V cache without updating it. `install_openpi_gemma`
  adds exactly these to transformers' Gemma classes while a pi model is built.
- lerobot imports torchvision at module level (datasets, transforms), but the only torchvision
  wheels reachable are CUDA builds that do not load against the CPU torch. None of the four
  policies calls torchvision on these paths, so an import stub stands in for it; any call into
  it raises.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import importlib.abc
import importlib.machinery
import io
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import types
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
LEROBOT_VERSION = "0.4.4"


# ----------------------------------------------------------------------------------------------
# Offline environment
# ----------------------------------------------------------------------------------------------


class _StubModule(types.ModuleType):
    """A module whose every attribute is a sub-module or a class that raises when instantiated."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        if name[:1].isupper():
            def unavailable(*_args, _where=f"{self.__name__}.{name}", **_kwargs):
                raise RuntimeError(f"{_where} is not available: torchvision is stubbed (see bench/real_graphs.py)")
            value = type(name, (), {"__init__": unavailable})
        else:
            value = _StubModule(f"{self.__name__}.{name}")
            value.__path__ = []
        setattr(self, name, value)
        return value


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self, root: str):
        self.root = root

    def find_spec(self, fullname, path, target=None):
        if fullname == self.root or fullname.startswith(self.root + "."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        pass


def prepare_offline_imports() -> None:
    """No hub access; a torchvision stub when the installed one cannot load (or none is)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    if any(isinstance(f, _StubFinder) for f in sys.meta_path):
        return
    try:
        import torchvision  # noqa: F401
    except Exception:  # missing, or a CUDA build failing to register its ops on the CPU torch
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        sys.meta_path.insert(0, _StubFinder("torchvision"))


def lerobot_available() -> str | None:
    """None when lerobot (the version this bench targets) imports, else the reason it does not."""
    prepare_offline_imports()
    try:
        import lerobot
    except Exception as exc:
        return f"lerobot is not importable: {type(exc).__name__}: {exc}"
    version = getattr(lerobot, "__version__", None)
    if version is None:
        from importlib.metadata import version as dist_version
        version = dist_version("lerobot")
    if version != LEROBOT_VERSION:
        return f"lerobot {version} is installed; this bench targets {LEROBOT_VERSION}"
    return None


# ----------------------------------------------------------------------------------------------
# openpi's Gemma extensions (transformers_replace), added to stock transformers
# ----------------------------------------------------------------------------------------------


def _gated_residual(x, y, gate):
    if x is None or y is None:
        return x if y is None else y
    return x + y if gate is None else x + y * gate


def install_openpi_gemma() -> None:
    """Give transformers' Gemma what openpi's patched copy has and LeRobot's pi0/pi0.5 call:
    norm(x, cond) -> (y, gate) with y = rms(x) * (1 + scale) + shift and (scale, shift, gate) =
    Linear(cond) when the config has use_adarms (else y = rms(x) * (1 + w), gate None); residuals
    x + y * gate; `adarms_cond` threaded through model and layers; a prefix K/V cache read by
    concatenation when use_cache is False; no sqrt(hidden) scaling of inputs_embeds (the caller
    scales token embeddings). Idempotent."""
    import torch
    from torch import nn
    from transformers.cache_utils import DynamicCache
    from transformers.modeling_outputs import BaseModelOutputWithPast
    from transformers.models.gemma import modeling_gemma as mg

    if getattr(mg, "_qvla_openpi", False):
        return

    class GemmaAdaNorm(nn.Module):  # no "RMSNorm" in the name: GemmaPreTrainedModel would zero .weight
        def __init__(self, dim: int, eps: float = 1e-6, cond_dim: int | None = None):
            super().__init__()
            self.eps, self.dim, self.cond_dim = eps, dim, cond_dim
            if cond_dim is None:
                self.weight = nn.Parameter(torch.zeros(dim))
                self.dense = None
            else:
                self.dense = nn.Linear(cond_dim, 3 * dim, bias=True)

        def forward(self, x, cond=None):
            dtype = x.dtype
            var = torch.mean(torch.square(x.float()), dim=-1, keepdim=True)
            normed = x * torch.rsqrt(var + self.eps)
            if cond is None or self.dense is None:
                return (normed * (1.0 + self.weight.float())).type_as(x), None
            modulation = self.dense(cond)
            if x.dim() == 3:
                modulation = modulation.unsqueeze(1)
            scale, shift, gate = torch.chunk(modulation, 3, dim=-1)
            return (normed * (1 + scale.float()) + shift.float()).to(dtype), gate.to(dtype)

    # GemmaDecoderLayer/GemmaModel construct GemmaRMSNorm(hidden, eps): while one of them is being
    # built, that name makes the norm its config asks for (adaptive when config.use_adarms).
    building: list = []
    decoder_init, model_init = mg.GemmaDecoderLayer.__init__, mg.GemmaModel.__init__

    stock_norm = mg.GemmaRMSNorm

    def make_norm(dim, eps=1e-6):
        if not building:  # built outside a Gemma layer/model: the stock norm
            return stock_norm(dim, eps=eps)
        config = building[-1]
        cond_dim = getattr(config, "adarms_cond_dim", None) if getattr(config, "use_adarms", False) else None
        return GemmaAdaNorm(dim, eps=eps, cond_dim=cond_dim)

    def decoder_layer_init(self, config, layer_idx):
        building.append(config)
        try:
            decoder_init(self, config, layer_idx)
        finally:
            building.pop()

    def model_init_(self, config):
        vocab = getattr(config, "qvla_vocab_size", None)
        if vocab is not None:  # the bench's small vocabulary (a 257k-row random init is slow)
            config.vocab_size = vocab
        building.append(config)
        try:
            model_init(self, config)
        finally:
            building.pop()

    def attention_forward(self, hidden_states, position_embeddings, attention_mask, past_key_values=None,
                          cache_position=None, use_cache=False, **kwargs):
        input_shape = hidden_states.shape[:-1]
        hidden_shape = (*input_shape, -1, self.head_dim)
        q = self.q_proj(hidden_states).view(hidden_shape).transpose(1, 2)
        k = self.k_proj(hidden_states).view(hidden_shape).transpose(1, 2)
        v = self.v_proj(hidden_states).view(hidden_shape).transpose(1, 2)
        cos, sin = position_embeddings
        q, k = mg.apply_rotary_pos_emb(q, k, cos, sin)
        if past_key_values is not None:
            if use_cache:
                k, v = past_key_values.update(k, v, self.layer_idx, {"sin": sin, "cos": cos, "cache_position": cache_position})
            else:
                prefix_k, prefix_v = past_key_values[self.layer_idx]
                k, v = torch.cat([prefix_k, k], dim=2), torch.cat([prefix_v, v], dim=2)
        out, weights = mg.eager_attention_forward(self, q, k, v, attention_mask, dropout=0.0, scaling=self.scaling)
        return self.o_proj(out.reshape(*input_shape, -1).contiguous()), weights

    def decoder_forward(self, hidden_states, attention_mask=None, position_ids=None, past_key_values=None,
                        use_cache=False, cache_position=None, position_embeddings=None, adarms_cond=None, **kwargs):
        residual = hidden_states
        hidden_states, gate = self.input_layernorm(hidden_states, cond=adarms_cond)
        hidden_states, _ = self.self_attn(hidden_states=hidden_states, position_embeddings=position_embeddings,
                                          attention_mask=attention_mask, past_key_values=past_key_values,
                                          cache_position=cache_position, use_cache=use_cache)
        hidden_states = _gated_residual(residual, hidden_states, gate)
        residual = hidden_states
        hidden_states, gate = self.post_attention_layernorm(hidden_states, cond=adarms_cond)
        return _gated_residual(residual, self.mlp(hidden_states), gate)

    def model_forward(self, input_ids=None, attention_mask=None, position_ids=None, past_key_values=None,
                      inputs_embeds=None, use_cache=None, cache_position=None, adarms_cond=None, **kwargs):
        if inputs_embeds is None:
            inputs_embeds = self.embed_tokens(input_ids)
        if use_cache and past_key_values is None:
            past_key_values = DynamicCache(config=self.config)
        if position_ids is None:
            position_ids = torch.arange(inputs_embeds.shape[1], device=inputs_embeds.device)[None]
        hidden = inputs_embeds
        position_embeddings = self.rotary_emb(hidden, position_ids)
        for layer in self.layers[: self.config.num_hidden_layers]:
            hidden = layer(hidden, attention_mask=attention_mask, position_ids=position_ids,
                           past_key_values=past_key_values, use_cache=use_cache, cache_position=cache_position,
                           position_embeddings=position_embeddings, adarms_cond=adarms_cond)
        hidden, _ = self.norm(hidden, cond=adarms_cond)
        return BaseModelOutputWithPast(last_hidden_state=hidden, past_key_values=past_key_values if use_cache else None)

    mg.GemmaRMSNorm = make_norm
    mg.GemmaDecoderLayer.__init__ = decoder_layer_init
    mg.GemmaModel.__init__ = model_init_
    mg.GemmaAttention.forward = attention_forward
    mg.GemmaDecoderLayer.forward = decoder_forward
    mg.GemmaModel.forward = model_forward
    mg._gated_residual = _gated_residual
    check = types.ModuleType("transformers.models.siglip.check")
    check.check_whether_transformers_replace_is_installed_correctly = lambda: True
    sys.modules[check.__name__] = check
    import transformers.models.siglip as siglip
    siglip.check = check
    mg._qvla_openpi = True


# ----------------------------------------------------------------------------------------------
# Sizes
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Scale:
    """How big a policy is built. None = the policy's default. Widths, heads, KV heads and head
    dims always stay at the default: they are what makes the graphs real."""

    llm_layers: int | None = 2
    expert_layers: int | None = 2
    vision_layers: int | None = 1
    vocab: int = 1024
    image_size: int | None = 112
    cameras: int = 1
    lang_tokens: int = 8
    chunk: int | None = None
    steps: int | None = 2
    batch: int = 1

    full_size: bool = False  # the denoise graph at the policy's default size

    @property
    def label(self) -> str:
        return "full" if self.full_size else "reduced"


REDUCED = Scale()
# Default config throughout except the vocabulary (not in the denoise graph) and the vision/LLM
# depth, which the denoise graph does not contain either (their K/V or features are its inputs).
FULL = Scale(llm_layers=1, expert_layers=None, vision_layers=1, vocab=1024, image_size=None, cameras=2,
             lang_tokens=16, chunk=None, steps=None, full_size=True)
# Only the denoise graph is built at FULL: its backbone enters as inputs, so the backbone's own
# depth (kept at 1 here) does not change the graph; the full loop is exported at REDUCED.


# ----------------------------------------------------------------------------------------------
# pi0 / pi0.5 (PaliGemma + Gemma expert)
# ----------------------------------------------------------------------------------------------


def randomize_norms(model, seed: int = 0, std: float = 0.1):
    """Random init leaves every norm's affine weight at its constant default (ones, or zeros for
    Gemma's 1 + w), so all norms of a graph hold one identical tensor, which dedup merges into a
    single shared initializer: nothing a trained policy has, and it stops smoothing from folding
    into them. Each norm parameter gets N(0, std) added."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if "norm" not in type(module).__name__.lower():
                continue
            for param in module.parameters(recurse=False):
                param.add_(torch.randn(param.shape, generator=gen) * std)
    return model


@contextlib.contextmanager
def _patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def build_pi(kind: str, scale: Scale, seed: int = 0):
    """LeRobot's PI0Pytorch / PI05Pytorch from config objects, random weights, float32, eval."""
    import torch

    prepare_offline_imports()
    install_openpi_gemma()
    if kind == "pi0":
        from lerobot.policies.pi0 import modeling_pi0 as mod
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
        core = mod.PI0Pytorch
    else:
        from lerobot.policies.pi05 import modeling_pi05 as mod
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
        core = mod.PI05Pytorch
    kwargs = {"dtype": "float32", "device": "cpu"}
    if scale.image_size:
        kwargs["image_resolution"] = (scale.image_size, scale.image_size)
    if scale.chunk:
        kwargs.update(chunk_size=scale.chunk, n_action_steps=scale.chunk)
    if scale.steps:
        kwargs["num_inference_steps"] = scale.steps
    config = Config(**kwargs)
    real_gemma_config, real_mapping = mod.get_gemma_config, mod.CONFIG_MAPPING

    def gemma_config(variant):
        c = real_gemma_config(variant)
        depth = scale.llm_layers if variant == config.paligemma_variant else scale.expert_layers
        if variant == config.paligemma_variant == config.action_expert_variant:
            raise ValueError("LLM and expert share a variant: depths cannot be told apart")
        if depth is not None:
            c.depth = depth
        return c

    class Mapping:  # CONFIG_MAPPING with the bench's vocabulary and vision depth
        def __getitem__(self, key):
            maker = real_mapping[key]

            def make(*args, **kw):
                cfg = maker(*args, **kw)
                text = getattr(cfg, "text_config", cfg)
                text.qvla_vocab_size = scale.vocab
                if scale.vision_layers is not None and hasattr(cfg, "vision_config"):
                    cfg.vision_config.num_hidden_layers = scale.vision_layers
                return cfg
            return make

    torch.manual_seed(seed)
    with _patched(mod, "get_gemma_config", gemma_config), _patched(mod, "CONFIG_MAPPING", Mapping()):
        model = core(config)
    return randomize_norms(model.float().eval(), seed)


class PiDenoiseStep:
    """nn.Module factory: one denoise step of pi0/pi0.5 given the prefix K/V of every layer.
    Inputs: [state (pi0 only)], x_t, timestep, prefix_pad_mask, past_k_0, past_v_0, ..."""

    @staticmethod
    def make(model, kind: str):
        from torch import nn

        class DenoiseStep(nn.Module):
            def __init__(self):
                super().__init__()
                self.model = model

            def forward(self, *args):
                if kind == "pi0":
                    state, x_t, timestep, prefix_pad_mask, *kv = args
                else:
                    x_t, timestep, prefix_pad_mask, *kv = args
                cache = [(kv[2 * i], kv[2 * i + 1]) for i in range(len(kv) // 2)]
                common = dict(prefix_pad_masks=prefix_pad_mask, past_key_values=cache, x_t=x_t, timestep=timestep)
                if kind == "pi0":
                    return self.model.denoise_step(state=state, **common)
                return self.model.denoise_step(**common)

        return DenoiseStep().eval()


def pi_denoise_inputs(model, kind: str, scale: Scale, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    cfg = model.config
    expert = model.paligemma_with_expert.gemma_expert.config
    image_tokens = (cfg.image_resolution[0] // 14) ** 2
    prefix = scale.cameras * image_tokens + scale.lang_tokens
    rng = np.random.default_rng(seed)
    inputs = {}
    if kind == "pi0":
        inputs["state"] = rng.standard_normal((batch, cfg.max_state_dim), dtype=np.float32)
    inputs["x_t"] = rng.standard_normal((batch, cfg.chunk_size, cfg.max_action_dim), dtype=np.float32)
    inputs["timestep"] = rng.uniform(0.05, 1.0, batch).astype(np.float32)
    mask = np.ones((batch, prefix), dtype=bool)
    mask[:, prefix - max(1, scale.lang_tokens // 4):] = False  # padded language tail
    inputs["prefix_pad_mask"] = mask
    for i in range(expert.num_hidden_layers):
        for name in ("k", "v"):
            inputs[f"past_{name}_{i}"] = rng.standard_normal(
                (batch, expert.num_key_value_heads, prefix, expert.head_dim), dtype=np.float32)
    return inputs


class PiSampleLoop:
    """nn.Module factory: LeRobot's sample_actions (prefix pass, then every Euler step unrolled).
    Inputs: image_0..image_{C-1}, image_masks (B, C) bool, lang_tokens, lang_masks, [state], noise."""

    @staticmethod
    def make(model, kind: str, cameras: int):
        from torch import nn

        class SampleLoop(nn.Module):
            def __init__(self):
                super().__init__()
                self.model = model

            def forward(self, *args):
                images, (image_masks, lang_tokens, lang_masks, *rest) = list(args[:cameras]), args[cameras:]
                masks = [image_masks[:, i] for i in range(cameras)]
                if kind == "pi0":
                    state, noise = rest
                    return self.model.sample_actions(images, masks, lang_tokens, lang_masks, state, noise=noise)
                (noise,) = rest
                return self.model.sample_actions(images, masks, lang_tokens, lang_masks, noise=noise)

        return SampleLoop().eval()


def pi_loop_inputs(model, kind: str, scale: Scale, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    cfg = model.config
    rng = np.random.default_rng(seed)
    res = cfg.image_resolution[0]
    inputs = {f"image_{i}": rng.uniform(-1, 1, (batch, 3, res, res)).astype(np.float32) for i in range(scale.cameras)}
    inputs["image_masks"] = np.ones((batch, scale.cameras), dtype=bool)
    inputs["lang_tokens"] = rng.integers(0, scale.vocab, (batch, scale.lang_tokens), dtype=np.int64)
    lang_masks = np.ones((batch, scale.lang_tokens), dtype=bool)
    lang_masks[:, scale.lang_tokens - max(1, scale.lang_tokens // 4):] = False
    inputs["lang_masks"] = lang_masks
    if kind == "pi0":
        inputs["state"] = rng.standard_normal((batch, cfg.max_state_dim), dtype=np.float32)
    inputs["noise"] = rng.standard_normal((batch, cfg.chunk_size, cfg.max_action_dim), dtype=np.float32)
    return inputs


# ----------------------------------------------------------------------------------------------
# SmolVLA (SmolVLM2-500M + interleaved self/cross-attention expert)
# ----------------------------------------------------------------------------------------------

# HuggingFaceTB/SmolVLM2-500M-Video-Instruct: SmolLM2-360M text model (960 wide, 15 heads, 5 KV
# heads of 64) and a SigLIP base-patch16-512 vision tower, pixel shuffle by 4. LeRobot reads this
# config from the hub even without weights; here it is a config object.
SMOLVLM2_500M_TEXT = dict(hidden_size=960, intermediate_size=2560, num_hidden_layers=32, num_attention_heads=15,
                          num_key_value_heads=5, head_dim=64, vocab_size=49280, rms_norm_eps=1e-5,
                          rope_theta=100000.0, max_position_embeddings=8192, hidden_act="silu",
                          tie_word_embeddings=False)
SMOLVLM2_500M_VISION = dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                            patch_size=16, image_size=512, num_channels=3)


def smolvlm_config(scale: Scale):
    from transformers import SmolVLMConfig

    text = dict(SMOLVLM2_500M_TEXT, vocab_size=scale.vocab)
    # LeRobot keeps the first num_vlm_layers (16) text layers; the rest are never run, so they are
    # not built. The reduced bench keeps scale.llm_layers.
    text["num_hidden_layers"] = scale.llm_layers or 16
    vision = dict(SMOLVLM2_500M_VISION)
    if scale.vision_layers is not None:
        vision["num_hidden_layers"] = scale.vision_layers
    if scale.image_size is not None:
        vision["image_size"] = scale.image_size
    return SmolVLMConfig(text_config=text, vision_config=vision, scale_factor=4, image_token_id=scale.vocab - 3)


def build_smolvla(scale: Scale, seed: int = 0):
    """LeRobot's VLAFlowMatching (SmolVLA's core) from a config object, random weights, float32.
    The tokenizer's two special-token ids it reads are set to ids inside the small vocabulary
    (they are embedded only with add_image_special_tokens, off by default)."""
    import torch

    prepare_offline_imports()
    from lerobot.policies.smolvla import smolvlm_with_expert as swe
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

    vlm_config = smolvlm_config(scale)
    tokenizer = types.SimpleNamespace(fake_image_token_id=scale.vocab - 2, global_image_token_id=scale.vocab - 1)
    kwargs = {"load_vlm_weights": False, "device": "cpu", "num_vlm_layers": vlm_config.text_config.num_hidden_layers}
    if scale.chunk:
        kwargs.update(chunk_size=scale.chunk, n_action_steps=scale.chunk)
    if scale.steps:
        kwargs["num_steps"] = scale.steps
    config = SmolVLAConfig(**kwargs)
    auto_config = types.SimpleNamespace(from_pretrained=lambda *a, **k: vlm_config)
    auto_processor = types.SimpleNamespace(from_pretrained=lambda *a, **k: types.SimpleNamespace(tokenizer=tokenizer))
    torch.manual_seed(seed)
    with _patched(swe, "AutoConfig", auto_config), _patched(swe, "AutoProcessor", auto_processor):
        model = VLAFlowMatching(config)
    return randomize_norms(model.float().eval(), seed)


class SmolDenoiseStep:
    """nn.Module factory: one SmolVLA denoise step given every VLM layer's K/V (B, P, KV heads, 64).
    Inputs: x_t, timestep, prefix_pad_mask, past_k_0, past_v_0, ..."""

    @staticmethod
    def make(model):
        from torch import nn

        class DenoiseStep(nn.Module):
            def __init__(self):
                super().__init__()
                self.model = model

            def forward(self, *args):
                x_t, timestep, prefix_pad_mask, *kv = args
                cache = {i: {"key_states": kv[2 * i], "value_states": kv[2 * i + 1]} for i in range(len(kv) // 2)}
                return self.model.denoise_step(prefix_pad_masks=prefix_pad_mask, past_key_values=cache, x_t=x_t,
                                               timestep=timestep)

        return DenoiseStep().eval()


def _smol_image_tokens(model) -> int:
    vision = model.vlm_with_expert.config.vision_config
    return (vision.image_size // vision.patch_size) ** 2 // model.vlm_with_expert.config.scale_factor ** 2


def smol_denoise_inputs(model, scale: Scale, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    cfg, text = model.config, model.vlm_with_expert.config.text_config
    prefix = scale.cameras * _smol_image_tokens(model) + scale.lang_tokens + 1  # + the state token
    rng = np.random.default_rng(seed)
    inputs = {"x_t": rng.standard_normal((batch, cfg.chunk_size, cfg.max_action_dim), dtype=np.float32),
              "timestep": rng.uniform(0.05, 1.0, batch).astype(np.float32)}
    mask = np.ones((batch, prefix), dtype=bool)
    mask[:, scale.lang_tokens - max(1, scale.lang_tokens // 4) + scale.cameras * _smol_image_tokens(model):-1] = False
    inputs["prefix_pad_mask"] = mask
    for i in range(model.vlm_with_expert.num_vlm_layers):
        for name in ("k", "v"):
            inputs[f"past_{name}_{i}"] = rng.standard_normal(
                (batch, prefix, text.num_key_value_heads, text.head_dim), dtype=np.float32)
    return inputs


class SmolSampleLoop:
    """nn.Module factory: SmolVLA's sample_actions. Inputs: image_0.., image_masks (B, C) bool,
    lang_tokens, lang_masks, state, noise."""

    @staticmethod
    def make(model, cameras: int):
        from torch import nn

        class SampleLoop(nn.Module):
            def __init__(self):
                super().__init__()
                self.model = model

            def forward(self, *args):
                images, (image_masks, lang_tokens, lang_masks, state, noise) = list(args[:cameras]), args[cameras:]
                masks = [image_masks[:, i] for i in range(cameras)]
                return self.model.sample_actions(images, masks, lang_tokens, lang_masks, state, noise=noise)

        return SampleLoop().eval()


def smol_loop_inputs(model, scale: Scale, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    cfg = model.config
    res = model.vlm_with_expert.config.vision_config.image_size
    rng = np.random.default_rng(seed)
    inputs = {f"image_{i}": rng.uniform(-1, 1, (batch, 3, res, res)).astype(np.float32) for i in range(scale.cameras)}
    inputs["image_masks"] = np.ones((batch, scale.cameras), dtype=bool)
    inputs["lang_tokens"] = rng.integers(0, scale.vocab - 3, (batch, scale.lang_tokens), dtype=np.int64)
    lang_masks = np.ones((batch, scale.lang_tokens), dtype=bool)
    lang_masks[:, scale.lang_tokens - max(1, scale.lang_tokens // 4):] = False
    inputs["lang_masks"] = lang_masks
    inputs["state"] = rng.standard_normal((batch, cfg.max_state_dim), dtype=np.float32)
    inputs["noise"] = rng.standard_normal((batch, cfg.chunk_size, cfg.max_action_dim), dtype=np.float32)
    return inputs


# ----------------------------------------------------------------------------------------------
# GR00T N1.5 (Eagle 2.5 VL backbone + cross/self-attention DiT, per-embodiment encoders)
# ----------------------------------------------------------------------------------------------

# nvidia/GR00T-N1.5-3B as LeRobot 0.4.4 builds it: Eagle 2.5 with a SigLIP so400m/14 vision tower
# and Qwen3-1.7B cut after layer 12 (select_layer), features 2048 wide straight into the action
# head (no projection); DiT of 16 blocks, 32 heads x 48, cross-attention to the features in the
# even blocks; 4 Euler steps over 16 actions. The Eagle config comes from the hub in LeRobot; here
# it is a config object.
GROOT_QWEN3 = dict(architectures=["Qwen3ForCausalLM"], hidden_size=2048, intermediate_size=6144,
                   num_hidden_layers=28, num_attention_heads=16, num_key_value_heads=8, head_dim=128,
                   vocab_size=151680, rms_norm_eps=1e-6, rope_theta=1000000.0, max_position_embeddings=40960,
                   tie_word_embeddings=True, hidden_act="silu")
GROOT_SIGLIP = dict(model_type="siglip_vision_model", hidden_size=1152, intermediate_size=4304, num_hidden_layers=27,
                    num_attention_heads=16, patch_size=14, image_size=224, num_channels=3)
GROOT_SELECT_LAYER = 12
GROOT_ACTION_HEAD = dict(
    action_dim=32, action_horizon=16, add_pos_embed=True, backbone_embedding_dim=2048, hidden_size=1024,
    input_embedding_dim=1536, max_action_dim=32, max_state_dim=64, model_dtype="float32", noise_beta_alpha=1.5,
    noise_beta_beta=1.0, noise_s=0.999, num_inference_timesteps=4, num_target_vision_tokens=32,
    num_timestep_buckets=1000, tune_diffusion_model=True, tune_projector=True, use_vlln=True, max_seq_len=1024,
    max_num_embodiments=32,
    diffusion_model_cfg=dict(attention_head_dim=48, cross_attention_dim=2048, dropout=0.2, final_dropout=True,
                             interleave_self_attention=True, norm_type="ada_norm", num_attention_heads=32,
                             num_layers=16, output_dim=1024, positional_embeddings=None),
    vl_self_attention_cfg=dict(attention_head_dim=64, dropout=0.2, final_dropout=True, num_attention_heads=32,
                               num_layers=4, positional_embeddings=None),
)


def build_groot(scale: Scale, seed: int = 0):
    """LeRobot's GR00TN15 from config objects with random weights (backbone weights off), float32.
    LLM depth = select_layer (LeRobot drops the layers above it)."""
    import torch

    prepare_offline_imports()
    from lerobot.policies.groot import groot_n1
    from lerobot.policies.groot.eagle2_hg_model.configuration_eagle2_5_vl import Eagle25VLConfig
    from lerobot.policies.groot.eagle2_hg_model.modeling_eagle2_5_vl import Eagle25VLForConditionalGeneration

    select_layer = scale.llm_layers or GROOT_SELECT_LAYER
    text = dict(GROOT_QWEN3, vocab_size=scale.vocab, num_hidden_layers=select_layer)
    vision = dict(GROOT_SIGLIP)
    if scale.vision_layers is not None:
        vision["num_hidden_layers"] = scale.vision_layers
    if scale.image_size is not None:
        vision["image_size"] = scale.image_size
    eagle = Eagle25VLConfig(vision_config=vision, text_config=text, select_layer=-1, downsample_ratio=0.5,
                            use_pixel_shuffle=True, mlp_connector_layers=2, image_token_index=scale.vocab - 1,
                            _attn_implementation="eager")
    eagle.text_config._attn_implementation = "eager"
    head = json.loads(json.dumps(GROOT_ACTION_HEAD))
    if scale.expert_layers is not None:
        head["diffusion_model_cfg"]["num_layers"] = scale.expert_layers
        head["vl_self_attention_cfg"]["num_layers"] = max(1, scale.expert_layers // 2)
    if scale.steps:
        head["num_inference_timesteps"] = scale.steps
    config = groot_n1.GR00TN15Config(
        backbone_cfg=dict(select_layer=select_layer, project_to_dim=None, tune_llm=False, tune_visual=False,
                          reproject_vision=False, use_flash_attention=False, load_bf16=False),
        action_head_cfg=head, action_horizon=head["action_horizon"], action_dim=head["action_dim"],
        compute_dtype="float32")
    auto_config = types.SimpleNamespace(from_pretrained=lambda *a, **k: eagle)
    from transformers import SiglipVisionModel

    # Eagle sets flash-attention on a SigLIP tower it builds itself (no such kernel on CPU); a tower
    # built beforehand with eager attention is passed in instead.
    eagle.vision_config._attn_implementation = "eager"
    auto_model = types.SimpleNamespace(from_config=lambda cfg, **k: Eagle25VLForConditionalGeneration(
        cfg, vision_model=SiglipVisionModel(cfg.vision_config)))
    torch.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()), _patched(groot_n1, "ensure_eagle_cache_ready", lambda *a: None), \
            _patched(groot_n1, "AutoConfig", auto_config), _patched(groot_n1, "AutoModel", auto_model):
        model = groot_n1.GR00TN15(config, local_model_path="")
    return randomize_norms(model.float().eval(), seed)


class GrootDenoiseStep:
    """nn.Module factory: one step of FlowmatchingActionHead.get_action's loop (its body, line by
    line), given the processed backbone features. Inputs: vl_embs, state, embodiment_id, x_t,
    timestep (the discretized bucket, int64). Output: the velocity."""

    @staticmethod
    def make(model):
        from torch import nn

        head = model.action_head

        class DenoiseStep(nn.Module):
            def __init__(self):
                super().__init__()
                self.action_head = head

            def forward(self, *args):
                import torch

                vl_embs, state, embodiment_id, actions, timesteps = args
                h = self.action_head
                state_features = h.state_encoder(state, embodiment_id)
                action_features = h.action_encoder(actions, timesteps, embodiment_id)
                if h.config.add_pos_embed:
                    pos_ids = torch.arange(action_features.shape[1], dtype=torch.long, device=actions.device)
                    action_features = action_features + h.position_embedding(pos_ids).unsqueeze(0)
                future_tokens = h.future_tokens.weight.unsqueeze(0).expand(vl_embs.shape[0], -1, -1)
                sa_embs = torch.cat((state_features, future_tokens, action_features), dim=1)
                model_output = h.model(hidden_states=sa_embs, encoder_hidden_states=vl_embs, timestep=timesteps)
                return h.action_decoder(model_output, embodiment_id)[:, -h.action_horizon:]

        return DenoiseStep().eval()


def _groot_tokens(model, scale: Scale) -> tuple[int, int]:
    """(image tokens per camera, total prompt length)."""
    n_image = model.backbone.eagle_model.num_image_token
    return n_image, scale.cameras * n_image + scale.lang_tokens


def groot_denoise_inputs(model, scale: Scale, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    head = model.action_head.config
    rng = np.random.default_rng(seed)
    _, length = _groot_tokens(model, scale)
    return {"vl_embs": rng.standard_normal((batch, length, head.backbone_embedding_dim), dtype=np.float32),
            "state": rng.standard_normal((batch, 1, head.max_state_dim), dtype=np.float32),
            "embodiment_id": rng.integers(0, head.max_num_embodiments, batch, dtype=np.int64),
            "x_t": rng.standard_normal((batch, head.action_horizon, head.action_dim), dtype=np.float32),
            "timestep": rng.integers(0, head.num_timestep_buckets, batch, dtype=np.int64)}


class GrootSampleLoop:
    """nn.Module factory: GR00TN15's backbone + get_action (the Euler loop unrolled), the initial
    noise given as an input (get_action draws it with torch.randn, which is redirected to it).
    Inputs: pixel_values (B*C, 3, H, W) as image_0 when C = 1, input_ids, attention_mask, state,
    embodiment_id, noise."""

    @staticmethod
    def make(model):
        from torch import nn
        from transformers.feature_extraction_utils import BatchFeature

        class SampleLoop(nn.Module):
            def __init__(self):
                super().__init__()
                self.model = model

            def forward(self, *args):
                import torch

                pixel_values, input_ids, attention_mask, state, embodiment_id, noise = args
                vl = BatchFeature(data={"eagle_pixel_values": pixel_values, "eagle_input_ids": input_ids,
                                        "eagle_attention_mask": attention_mask, "eagle_image_sizes": None})
                backbone_output = self.model.backbone(vl)
                action_input = BatchFeature(data={"state": state, "embodiment_id": embodiment_id})
                with _patched(torch, "randn", lambda *a, **k: noise):
                    return self.model.action_head.get_action(backbone_output, action_input)["action_pred"]

        return SampleLoop().eval()


def groot_loop_inputs(model, scale: Scale, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    head = model.action_head.config
    vision = model.backbone.eagle_model.config.vision_config
    rng = np.random.default_rng(seed)
    n_image, length = _groot_tokens(model, scale)
    image_token = model.backbone.eagle_model.image_token_index
    ids = rng.integers(0, scale.vocab - 1, (batch, length), dtype=np.int64)
    ids[:, : scale.cameras * n_image] = image_token
    return {"image_0": rng.uniform(-1, 1, (batch * scale.cameras, 3, vision.image_size, vision.image_size)).astype(np.float32),
            "input_ids": ids, "attention_mask": np.ones((batch, length), dtype=np.int64),
            "state": rng.standard_normal((batch, 1, head.max_state_dim), dtype=np.float32),
            "embodiment_id": rng.integers(0, head.max_num_embodiments, batch, dtype=np.int64),
            "noise": rng.standard_normal((batch, head.action_horizon, head.action_dim), dtype=np.float32)}


# ----------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------


def export_onnx(module, inputs: dict[str, np.ndarray], path: Path, output_name: str = "actions",
                dynamic_batch: bool = True, optimize: bool = True) -> dict:
    """Dynamo export with named inputs and a dynamic batch axis; weights go to external data
    (`<name>.data` beside the model) when the model is over 2 GB. Written to a temporary name first."""
    import torch

    args = tuple(torch.from_numpy(v) for v in inputs.values())
    names = list(inputs)
    dynamic = None
    if dynamic_batch:
        batch = torch.export.Dim("batch", min=1, max=1024)
        dynamic = (tuple({0: batch} for _ in names),)  # the wrappers take *args
    size = sum(p.numel() * p.element_size() for p in module.parameters())
    external = size > 1.8 * 2**30
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.onnx")
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(module, args, dynamo=True, input_names=names, output_names=[output_name],
                                    dynamic_shapes=dynamic, optimize=optimize, verbose=False)
        program.save(str(tmp), external_data=external)
    seconds = time.perf_counter() - start
    data_tmp = tmp.with_name(tmp.name + ".data")
    if data_tmp.exists():
        _rewrite_external_location(tmp, data_tmp.name, path.name + ".data")
        data_tmp.replace(path.with_name(path.name + ".data"))
    tmp.replace(path)
    return {"export_seconds": round(seconds, 1), "external_data": external, "dynamic_batch": _has_dynamic_batch(path)}


def _has_dynamic_batch(path: Path) -> bool:
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    return all(bool(v.type.tensor_type.shape.dim[0].dim_param) for v in graph.input if v.type.tensor_type.shape.dim)


def _rewrite_external_location(model_path: Path, old: str, new: str) -> None:
    import onnx

    model = onnx.load(str(model_path), load_external_data=False)
    for tensor in model.graph.initializer:
        for entry in tensor.external_data:
            if entry.key == "location" and entry.value == old:
                entry.value = new
    onnx.save(model, str(model_path))


# ----------------------------------------------------------------------------------------------
# Module inventory: the ground truth the compile report is checked against
# ----------------------------------------------------------------------------------------------

_ATTN_LEAF = {"q_proj": "q", "k_proj": "k", "v_proj": "v", "o_proj": "o", "out_proj": "o",
              "to_q": "q", "to_k": "k", "to_v": "v", "to_out.0": "o"}


def module_paths(model_path: Path) -> dict[str, str]:
    """ONNX node name -> module path of every MatMul/Gemm, from the dynamo exporter's
    pkg.torch.onnx.name_scopes (the innermost scope is the op; the one above it the module)."""
    import onnx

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


# ----------------------------------------------------------------------------------------------
# Compiling with the command line, and running the result
# ----------------------------------------------------------------------------------------------


# A child's ru_maxrss includes the RSS of the parent it was forked from (Linux keeps the max across
# exec), so the child reports its own peak instead: VmHWM of its post-exec address space, at exit.
_PEAK_PREFIX = ("import atexit, os, sys\n"
                "def _peak():\n"
                "    line = next(l for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
                "    open(os.environ['QVLA_BENCH_PEAK_FILE'], 'w').write(line.split()[1])\n"
                "atexit.register(_peak)\n")


def run_cli(args: list[str]) -> dict:
    """Run `qvla-compile ARGS` at the lowest priority; wall time and the process's peak RSS."""
    return run_python(_PEAK_PREFIX + "from qvla_compiler.cli import main\nsys.exit(main(sys.argv[1:]))\n", args)


def run_python(code: str, args: list[str]) -> dict:
    with tempfile.TemporaryFile() as out, tempfile.NamedTemporaryFile("r", suffix=".peak") as peak:
        env = dict(os.environ, QVLA_BENCH_PEAK_FILE=peak.name)
        start = time.perf_counter()
        proc = subprocess.run(["nice", "-n", "19", sys.executable, "-c", code, *args], stdout=out,
                              stderr=subprocess.STDOUT, cwd=REPO, env=env)
        seconds = time.perf_counter() - start
        out.seek(0)
        text = out.read().decode(errors="replace")
        kb = peak.read().strip()
    return {"returncode": proc.returncode, "seconds": round(seconds, 1),
            "peak_rss_mb": round(int(kb) / 1024) if kb else None, "output": text}


def ort_session(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def output_error(reference: np.ndarray, value: np.ndarray) -> dict:
    ref, val = reference.astype(np.float64), value.astype(np.float64)
    return {"rel_l2": float(np.linalg.norm(val - ref) / (np.linalg.norm(ref) + 1e-30)),
            "max_abs": float(np.abs(val - ref).max()), "ref_max_abs": float(np.abs(ref).max())}


# ----------------------------------------------------------------------------------------------
# Policies and the driver
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Policy:
    """How to build one policy and its two graphs. `graphs[name](model, scale)` returns
    (nn.Module, inputs(batch, seed) -> dict of numpy arrays)."""

    name: str
    build: object
    graphs: dict
    expected: object
    reduced: Scale = REDUCED
    full: Scale = FULL


def _pi_policy(kind: str) -> Policy:
    return Policy(
        kind,
        build=lambda scale: build_pi(kind, scale),
        graphs={
            "denoise": lambda m, s: (PiDenoiseStep.make(m, kind), lambda b, seed: pi_denoise_inputs(m, kind, s, b, seed)),
            "loop": lambda m, s: (PiSampleLoop.make(m, kind, s.cameras), lambda b, seed: pi_loop_inputs(m, kind, s, b, seed)),
        },
        expected=EXPECTED[kind],
    )


POLICIES = {
    "pi0": _pi_policy("pi0"),
    "pi05": _pi_policy("pi05"),
    "smolvla": Policy(
        "smolvla",
        build=build_smolvla,
        graphs={
            "denoise": lambda m, s: (SmolDenoiseStep.make(m), lambda b, seed: smol_denoise_inputs(m, s, b, seed)),
            "loop": lambda m, s: (SmolSampleLoop.make(m, s.cameras), lambda b, seed: smol_loop_inputs(m, s, b, seed)),
        },
        expected=EXPECTED["smolvla"],
        # SigLIP patch 16 and a pixel shuffle by 4: the image side must be a multiple of 64
        reduced=dataclasses.replace(REDUCED, image_size=256),
        # the expert has one layer per VLM layer (16) and reads each one's K/V: the VLM's depth is
        # the expert's, so it stays at the default
        full=dataclasses.replace(FULL, llm_layers=None),
    ),
    "groot": Policy(
        "groot",
        build=build_groot,
        graphs={
            "denoise": lambda m, s: (GrootDenoiseStep.make(m), lambda b, seed: groot_denoise_inputs(m, s, b, seed)),
            "loop": lambda m, s: (GrootSampleLoop.make(m), lambda b, seed: groot_loop_inputs(m, s, b, seed)),
        },
        expected=EXPECTED["groot"],
        full=dataclasses.replace(FULL, llm_layers=1, cameras=1),
    ),
}
CALIB_SAMPLES = 8
BITS = ("w8a8", "w4a8")


def run_graph(policy: Policy, model, scale: Scale, graph: str, workdir: Path, bits=BITS) -> dict:
    """Export one graph, check it against eager, explain it, compile it and check the result."""
    import torch

    module, make_inputs = policy.graphs[graph](model, scale)
    onnx_path = workdir / f"{policy.name}-{scale.label}-{graph}.onnx"
    entry: dict = {"scale": dataclasses.asdict(scale)}
    entry["export"] = export_onnx(module, make_inputs(2, 0), onnx_path)
    if not entry["export"]["dynamic_batch"]:
        # The exporter specialized the batch (model code loops over it in Python): export what a
        # user deploying at batch 1 would have.
        entry["export"] = export_onnx(module, make_inputs(1, 0), onnx_path, dynamic_batch=False)
        entry["export"]["batch_specialized"] = "torch.export specialized the batch axis; exported at batch 1"
    entry["onnx_bytes"] = _file_bytes(onnx_path)
    held_out = [make_inputs(1, 100 + i) for i in range(4)]
    with torch.no_grad():
        eager = np.concatenate([module(*[torch.from_numpy(v) for v in x.values()]).numpy() for x in held_out])
    floating = run_samples(onnx_path, held_out)
    entry["export"]["vs_eager"] = output_error(eager, floating)
    paths = module_paths(onnx_path)
    explain = run_cli([str(onnx_path), "--explain"])
    entry["explain"] = {k: explain[k] for k in ("returncode", "seconds", "peak_rss_mb")}
    entry["explain"]["table"] = explain["output"].strip().splitlines()
    calib = workdir / f"{onnx_path.stem}.calib.npz"
    samples = [make_inputs(1, 1000 + i) for i in range(CALIB_SAMPLES)]
    np.savez(calib, **{k: np.concatenate([s[k] for s in samples]) for k in samples[0]})
    floating_calib = run_samples(onnx_path, samples)
    entry["compiles"] = {}
    for b in bits:
        out = workdir / f"{onnx_path.stem}.{b}.onnx"
        report_path = workdir / f"{onnx_path.stem}.{b}.report.json"
        report_path.unlink(missing_ok=True)
        run = run_cli([str(onnx_path), "--calib", str(calib), "-o", str(out), "--bits", b, "--report", str(report_path)])
        result = {k: run[k] for k in ("returncode", "seconds", "peak_rss_mb")}
        result["via"] = "qvla-compile"
        if run["returncode"] != 0 and not entry["export"]["dynamic_batch"]:
            # By default qvla-compile feeds calibration batches of 8; a batch-1 graph needs batches
            # of 1: `--calib-batch 1` where the CLI has it, else the Python API's calib_batch.
            result["cli_error"] = run["output"].strip().splitlines()[-3:]
            if _cli_has_option("--calib-batch"):
                run = run_cli([str(onnx_path), "--calib", str(calib), "-o", str(out), "--bits", b, "--report",
                               str(report_path), "--calib-batch", "1"])
                result["via"] = "qvla-compile --calib-batch 1"
            else:
                run = run_api_compile(onnx_path, calib, out, b, report_path, calib_batch=1)
                result["via"] = "compile_model(QuantConfig(calib_batch=1))"
            result.update({k: run[k] for k in ("returncode", "seconds", "peak_rss_mb")})
        if run["returncode"] != 0 or not report_path.exists():
            result["error"] = run["output"].strip().splitlines()[-20:]
            entry["compiles"][b] = result
            continue
        report = json.loads(report_path.read_text())
        result.update(roles=report["roles"], census=report["census"], compile_seconds=report.get("compile_seconds"),
                      nodes_before=report["nodes_before"], nodes_after=report["nodes_after"])
        result["check"] = check_report(report, paths, policy.expected)
        result["vs_float"] = output_error(floating, run_samples(out, held_out))
        # on the samples the scales were fitted on, for contrast with the held-out error
        result["vs_float_on_calib"] = output_error(floating_calib, run_samples(out, samples))
        result["output_bytes"] = _file_bytes(out)
        entry["compiles"][b] = result
    return entry


def _cli_has_option(option: str) -> bool:
    return option in run_cli(["--help"])["output"]


def _file_bytes(path: Path) -> int:
    return path.stat().st_size + sum(p.stat().st_size for p in path.parent.glob(path.name + ".data"))


def run_samples(path: Path, samples: list[dict]) -> np.ndarray:
    session = ort_session(path)
    return np.concatenate([session.run(None, x)[0] for x in samples])


def run_api_compile(model: Path, calib: Path, out: Path, bits: str, report: Path, calib_batch: int) -> dict:
    """The CLI's compile through the Python API with a calibration batch size, in a subprocess
    (so its time and peak memory are measured like the CLI's)."""
    code = _PEAK_PREFIX + ("import json\n"
            "from qvla_compiler.core.calib_buffer import load_calibration_buffer\n"
            "from qvla_compiler.compiler import compile_model\n"
            "from qvla_compiler.core.config import QuantConfig\n"
            "from qvla_compiler.core.model_io import load_model, save_model\n"
            "model_path, calib, out, bits, report, batch = sys.argv[1:]\n"
            "model = load_model(model_path)\n"
            "result = compile_model(model, load_calibration_buffer(calib, model), QuantConfig(bits=bits, calib_batch=int(batch)))\n"
            "open(report, 'w').write(json.dumps(result.report, indent=1))\n"
            "sys.exit(3) if result.left_float else save_model(result.model, out)\n")
    return run_python(code, [str(model), str(calib), str(out), bits, str(report), str(calib_batch)])


def versions() -> dict:
    from importlib.metadata import version

    out = {"python": sys.version.split()[0]}
    for dist in ("torch", "onnx", "onnxruntime", "onnxscript", "onnx-ir", "transformers", "lerobot"):
        try:
            out[dist] = version(dist)
        except Exception:
            out[dist] = None
    return out


def save_results(update: dict, path: Path = RESULTS / "real_graphs.json") -> dict:
    """Merge `update` ({policy: {scale: {graph: entry}}}) into the results file; rewrite the table."""
    data = json.loads(path.read_text()) if path.exists() else {}
    data["environment"] = versions()
    policies = data.setdefault("policies", {})
    for name, scales in update.items():
        for scale, graphs in scales.items():
            policies.setdefault(name, {}).setdefault(scale, {}).update(graphs)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)
    markdown = path.with_suffix(".md")
    tmp = markdown.with_suffix(".md.tmp")
    tmp.write_text(results_table(data))
    tmp.replace(markdown)
    return data


# Causes recognized in a result, so the report says why a graph is not handled (each test reads the
# recorded data; none is asserted by hand).
def results_table(data: dict) -> str:
    env = data.get("environment", {})
    lines = ["# Real VLA graphs through qvla-compile", "",
             "Written by `bench/real_graphs.py` (method in its docstring); do not edit by hand. LeRobot "
             f"{env.get('lerobot')}, transformers {env.get('transformers')}, torch {env.get('torch')}, onnxruntime "
             f"{env.get('onnxruntime')}. Random weights, built offline.", "",
             "- `reduced`: 2 LLM and 2 expert layers (GR00T: select_layer 2, 2 DiT blocks), 1 vision layer, vocabulary "
             "1024, 2 Euler steps; widths, heads, KV heads and head dims at the default.",
             "- `full`: the denoise graph with the action expert at its default depth and size (pi0/pi0.5: Gemma 300M, "
             "18 layers; SmolVLA: 16 layers, 720 wide); the backbone enters as its K/V, so its depth does not change "
             "the graph.",
             "- `check`: every LLM linear and action-expert MLP quantized on an integer kernel, every action q/k/v/o "
             "float, nothing else quantized (the issue's checks). `roles exact`: every linear's role and region equal "
             "the module inventory's (module path from `pkg.torch.onnx.name_scopes`).",
             "- `rel err`: relative L2 of the compiled graph's output vs the float graph's on 4 held-out random "
             "inputs; `on calib`: on the 8 calibration samples. `peak MB`: the compiler process's VmHWM.", "",
             "| policy | size | graph | linears (llm / action mlp / action attn) | bits | check | rel err | on calib "
             "| compile s | peak MB | onnx MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    notes: dict[tuple, list[str]] = {}  # (graph, lines) -> the bits they hold for
    roles = []
    for name, scales in data.get("policies", {}).items():
        for scale, graphs in scales.items():
            for graph, entry in graphs.items():
                where = f"{name} {scale} {graph}"
                if "compiles" not in entry:
                    lines.append(f"| {name} | {scale} | {graph} | - | - | not run | | | | | |")
                    notes.setdefault((where, (entry.get("error", "unknown error"),)), [])
                    continue
                size = f"{entry['onnx_bytes'] / 2**20:.0f}" + (" (external data)" if entry["export"]["external_data"] else "")
                for b, c in entry["compiles"].items():
                    if "check" not in c:
                        lines.append(f"| {name} | {scale} | {graph} | - | {b} | compile failed (exit {c['returncode']}) "
                                     f"| | | {c['seconds']} | {c['peak_rss_mb']} | {size} |")
                        text = (f"exit {c['returncode']}: `{(c.get('error') or ['?'])[-1]}`",)
                        notes.setdefault((where, text), []).append(b)
                        continue
                    chk, inv = c["check"], c["check"]["inventory"]
                    status = "pass" if chk["passed"] else f"FAIL ({len(chk['failures'])} linears)"
                    status += "; roles exact" if chk["roles_match"] else f"; {len(chk['role_mismatches'])} roles differ"
                    if c["via"] != "qvla-compile":
                        status += f"; default CLI failed, compiled with `{c['via']}`"
                    lines.append(f"| {name} | {scale} | {graph} | {inv['llm_linears']} / {inv['action_mlp']} / "
                                 f"{inv['action_attn']} | {b} | {status} | {c['vs_float']['rel_l2']:.3g} | "
                                 f"{c['vs_float_on_calib']['rel_l2']:.3g} | {c['seconds']} | {c['peak_rss_mb']} | {size} |")
                    if b == next(iter(entry["compiles"])):
                        roles.append(f"| {name} | {scale} | {graph} | {entry['model']['parameters'] / 1e6:.0f}M | "
                                     f"{entry['export']['export_seconds']} | {entry['export']['vs_eager']['rel_l2']:.1e} | "
                                     + ", ".join(f"{k} {v}" for k, v in c["roles"].items()) + " |")
                    if not chk["passed"] or not chk["roles_match"]:
                        summary = {}
                        for m in chk["role_mismatches"]:
                            key = f"{m['module'].split('.layers.')[0].rsplit('.', 1)[-1]} {m['module'].rsplit('.', 1)[-1]}: " \
                                  f"expected {m['expected']}, found {m['found']}"
                            summary[key] = summary.get(key, 0) + 1
                        text = (f"{len(chk['failures'])} check failures, {len(chk['role_mismatches'])} role mismatches"
                                + (f" ({'; '.join(f'{k} x{v}' for k, v in summary.items())})" if summary else ""),
                                *(f"failing: {f}" for f in chk["failures"][:6]))
                        notes.setdefault((where, text), []).append(b)
    lines += ["", "## Roles found (first bits of each graph)", "",
              "| policy | size | graph | built model params | export s | export vs eager | region/role counts |",
              "|---|---|---|---|---|---|---|", *roles]
    lines += ["", "## Not handled, and why", ""]
    for (where, text), bits in notes.items():
        lines.append(f"- **{where}{' ' + ', '.join(bits) if bits else ''}**: {text[0]}")
        lines += [f"  - {t}" for t in text[1:]]
    if not notes:
        lines.append("Every graph passes every check.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", choices=sorted(POLICIES), help="default: all")
    parser.add_argument("--full", action="store_true", help="the denoise graph at the policy's default size")
    parser.add_argument("--graph", choices=("denoise", "loop", "both"), default="both")
    parser.add_argument("--bits", action="append", choices=BITS)
    parser.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "qvla-real-graphs")
    args = parser.parse_args(argv)
    reason = lerobot_available()
    if reason:
        print(f"real_graphs: {reason}", file=sys.stderr)
        return 2
    graphs = ["denoise"] if args.full else (["denoise", "loop"] if args.graph == "both" else [args.graph])
    for name in args.policy or sorted(POLICIES):
        policy = POLICIES[name]
        scale = policy.full if args.full else policy.reduced
        start = time.perf_counter()
        model = policy.build(scale)
        built = {"build_seconds": round(time.perf_counter() - start, 1),
                 "parameters": int(sum(p.numel() for p in model.parameters()))}
        for graph in graphs:
            print(f"[{name} {scale.label} {graph}] exporting and compiling ...", flush=True)
            try:
                entry = run_graph(policy, model, scale, graph, args.workdir, tuple(args.bits or BITS))
            except Exception as exc:  # recorded, not hidden: the table says where it stopped
                entry = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:300]}
            entry["model"] = built
            save_results({name: {scale.label: {graph: entry}}})
            print(json.dumps({k: v for k, v in entry.items() if k != "explain"}, indent=1)[:3000], flush=True)
        del model
    return 0


if __name__ == "__main__":
    sys.exit(main())
