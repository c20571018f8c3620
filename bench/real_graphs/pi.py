"""pi0 / pi0.5 (PaliGemma + Gemma expert): LeRobot's model built offline from config objects and
random inputs for its graphs. The graph modules are the package's (qvla_compiler/models/
lerobot_pi_graphs.py: what `qvla-export --lerobot` exports from a saved folder)."""

from __future__ import annotations

import numpy as np

from bench.real_graphs.common import Scale, patched, randomize_norms
from bench.real_graphs.offline_stubs import prepare_offline_imports
from qvla_compiler.models.openpi_gemma import install_openpi_gemma


def build_pi(kind: str, scale: Scale, seed: int = 0):
    """LeRobot's PI0Pytorch / PI05Pytorch from config objects, random weights, float32, eval."""
    import torch  # optional: torch (the lerobot extra)

    prepare_offline_imports()
    install_openpi_gemma()
    if kind == "pi0":
        # optional: lerobot (the lerobot extra)
        from lerobot.policies.pi0 import modeling_pi0 as mod
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
        core = mod.PI0Pytorch
    else:
        # optional: lerobot (the lerobot extra)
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
    with patched(mod, "get_gemma_config", gemma_config), patched(mod, "CONFIG_MAPPING", Mapping()):
        model = core(config)
    return randomize_norms(model.float().eval(), seed)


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

