"""openpi's Gemma extensions (transformers_replace), added to stock transformers for pi0/pi0.5."""

from __future__ import annotations

import sys
import types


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
    # optional: torch, transformers (the lerobot extra)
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
    import transformers.models.siglip as siglip  # optional: transformers (the lerobot extra)
    siglip.check = check
    mg._qvla_openpi = True

