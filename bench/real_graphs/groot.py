"""GR00T N1.5 (Eagle 2.5 VL backbone + cross/self-attention DiT, per-embodiment encoders): LeRobot's
model built offline, its denoise step and sampling loop as nn.Modules, and random inputs for each."""

from __future__ import annotations

import contextlib
import io
import json
import types

import numpy as np

from bench.real_graphs.common import Scale, patched, randomize_norms
from bench.real_graphs.offline_stubs import prepare_offline_imports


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
    import torch  # optional: torch (the lerobot extra)

    prepare_offline_imports()
    # optional: lerobot (the lerobot extra)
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
    from transformers import SiglipVisionModel  # optional: transformers (the lerobot extra)

    # Eagle sets flash-attention on a SigLIP tower it builds itself (no such kernel on CPU); a tower
    # built beforehand with eager attention is passed in instead.
    eagle.vision_config._attn_implementation = "eager"
    auto_model = types.SimpleNamespace(from_config=lambda cfg, **k: Eagle25VLForConditionalGeneration(
        cfg, vision_model=SiglipVisionModel(cfg.vision_config)))
    torch.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()), patched(groot_n1, "ensure_eagle_cache_ready", lambda *a: None), \
            patched(groot_n1, "AutoConfig", auto_config), patched(groot_n1, "AutoModel", auto_model):
        model = groot_n1.GR00TN15(config, local_model_path="")
    return randomize_norms(model.float().eval(), seed)


class GrootDenoiseStep:
    """nn.Module factory: one step of FlowmatchingActionHead.get_action's loop (its body, line by
    line), given the processed backbone features. Inputs: vl_embs, state, embodiment_id, x_t,
    timestep (the discretized bucket, int64). Output: the velocity."""

    @staticmethod
    def make(model):
        from torch import nn  # optional: torch (the lerobot extra)

        head = model.action_head

        class DenoiseStep(nn.Module):
            def __init__(self):
                super().__init__()
                self.action_head = head

            def forward(self, *args):
                import torch  # optional: torch (the lerobot extra)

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
        # optional: torch, transformers (the lerobot extra)
        from torch import nn
        from transformers.feature_extraction_utils import BatchFeature

        class SampleLoop(nn.Module):
            def __init__(self):
                super().__init__()
                self.model = model

            def forward(self, *args):
                import torch  # optional: torch (the lerobot extra)

                pixel_values, input_ids, attention_mask, state, embodiment_id, noise = args
                vl = BatchFeature(data={"eagle_pixel_values": pixel_values, "eagle_input_ids": input_ids,
                                        "eagle_attention_mask": attention_mask, "eagle_image_sizes": None})
                backbone_output = self.model.backbone(vl)
                action_input = BatchFeature(data={"state": state, "embodiment_id": embodiment_id})
                with patched(torch, "randn", lambda *a, **k: noise):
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

