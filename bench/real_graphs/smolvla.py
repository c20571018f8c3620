"""SmolVLA (SmolVLM2-500M + interleaved self/cross-attention expert): LeRobot's model built offline,
its denoise step and sampling loop as nn.Modules, and random inputs for each."""

from __future__ import annotations

import types

import numpy as np

from bench.real_graphs.common import Scale, patched, randomize_norms
from bench.real_graphs.offline_stubs import prepare_offline_imports
from qvla_compiler.models.lerobot_graphs import SmolVLAGraphs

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
    from transformers import SmolVLMConfig  # optional: transformers (the lerobot extra)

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
    import torch  # optional: torch (the lerobot extra)

    prepare_offline_imports()
    # optional: lerobot (the lerobot extra)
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
    with patched(swe, "AutoConfig", auto_config), patched(swe, "AutoProcessor", auto_processor):
        model = VLAFlowMatching(config)
    return randomize_norms(model.float().eval(), seed)


class SmolDenoiseStep:
    """nn.Module factory: one SmolVLA denoise step given every VLM layer's K/V (B, P, KV heads, 64).
    Inputs: x_t, timestep, prefix_pad_mask, past_k_0, past_v_0, ... (qvla_compiler.models.lerobot_graphs)."""

    @staticmethod
    def make(model):
        return SmolVLAGraphs(model, cameras=0).denoise_module()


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
    lang_tokens, lang_masks, state, noise (qvla_compiler.models.lerobot_graphs)."""

    @staticmethod
    def make(model, cameras: int):
        return SmolVLAGraphs(model, cameras=cameras).chunk_module()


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

