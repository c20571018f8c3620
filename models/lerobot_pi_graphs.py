"""pi0 / pi0.5's deployment graphs (LeRobot's PI0Pytorch / PI05Pytorch: PaliGemma + a Gemma expert).

The same three graphs as SmolVLA's (models/lerobot_graphs.py), as LeRobot's ``sample_actions`` runs them:

- ``prefix``: ``embed_prefix`` (SigLIP per camera, the language embedding) and the PaliGemma pass
  that fills the K/V cache. Inputs ``image_0`` .. ``image_{C-1}``, ``image_masks``, ``lang_tokens``,
  ``lang_masks``; outputs ``prefix_pad_mask`` and each PaliGemma layer's ``past_k_i`` / ``past_v_i``
  (batch, KV heads, prefix, head dim).
- ``denoise``: ``denoise_step`` given the prefix K/V. Inputs ``state`` (pi0 only: its state is a
  suffix token; pi0.5 reads the state as text, in ``lang_tokens``), ``x_t``, ``timestep``,
  ``prefix_pad_mask``, the K/V; output ``v_t``. Sampling: x = noise at t = 1, x = x - v_t / N, N =
  ``num_inference_steps``.
- ``chunk``: ``sample_actions`` whole, N steps unrolled (``--unroll N``).

Building a pi model needs openpi's Gemma (models/openpi_gemma.py); models/lerobot.py installs it.
"""

from __future__ import annotations

import numpy as np
import torch

from .lerobot_graphs import FlowMatchingGraphs, graph_module


class PiGraphs(FlowMatchingGraphs):
    """pi0's or pi0.5's three graphs over ``model`` (a PI0Pytorch / PI05Pytorch, float32, eval)."""

    fixed_batch = ()
    kv_source = "PaliGemma"
    steps_field = "num_inference_steps"

    def __init__(self, model, kind: str, cameras: int | None = None):
        self.model, self.type = model, kind
        self.config = model.config
        self.cameras = len(self.config.image_features) if cameras is None else int(cameras)
        self.image_hw = tuple(int(s) for s in self.config.image_resolution)
        self.lang_len = int(self.config.tokenizer_max_length)
        paligemma = model.paligemma_with_expert.paligemma
        text = paligemma.config.text_config
        self.kv_heads, self.head_dim = int(text.num_key_value_heads), int(text.head_dim)
        self.layers = int(text.num_hidden_layers)
        self.vocab = int(paligemma.get_input_embeddings().num_embeddings)
        self.steps = int(self.config.num_inference_steps)
        self.state_in_denoise = kind == "pi0"
        self.state_enters = ("the denoise graph's state input (a suffix token)" if kind == "pi0" else
                             "lang_tokens: the preprocessor writes the normalized state into the prompt as 256-bin text")
        # sample_actions sets these before its passes; the graphs run the same (eager) attention
        paligemma.language_model.config._attn_implementation = "eager"  # noqa: SLF001
        model.paligemma_with_expert.gemma_expert.model.config._attn_implementation = "eager"  # noqa: SLF001

    # --- the modules ---

    def prefix_module(self):
        from lerobot.policies.pi0.modeling_pi0 import make_att_2d_masks  # optional: the lerobot extra

        cameras = self.cameras

        def prefix(m, *args):
            images, (image_masks, lang_tokens, lang_masks) = list(args[:cameras]), args[cameras:]
            masks = [image_masks[:, i] for i in range(cameras)]
            embs, pad_masks, att_masks = m.embed_prefix(images, masks, lang_tokens, lang_masks)
            att_4d = m._prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))  # noqa: SLF001
            positions = torch.cumsum(pad_masks, dim=1) - 1
            _, cache = m.paligemma_with_expert.forward(attention_mask=att_4d, position_ids=positions,
                                                       past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
            kv = [t for i in range(len(cache)) for t in cache[i][:2]]
            return (pad_masks, *kv)

        return graph_module(self.model, prefix, "Prefix")

    def denoise_module(self):
        with_state = self.state_in_denoise

        def denoise(m, *args):
            state, (x_t, timestep, prefix_pad_mask, *kv) = (args[0], args[1:]) if with_state else (None, args)
            cache = [(kv[2 * i], kv[2 * i + 1]) for i in range(len(kv) // 2)]
            common = dict(prefix_pad_masks=prefix_pad_mask, past_key_values=cache, x_t=x_t, timestep=timestep)
            return m.denoise_step(state=state, **common) if with_state else m.denoise_step(**common)

        return graph_module(self.model, denoise, "DenoiseStep")

    def chunk_module(self):
        cameras, with_state = self.cameras, self.state_in_denoise

        def chunk(m, *args):
            images, (image_masks, lang_tokens, lang_masks, *rest) = list(args[:cameras]), args[cameras:]
            masks = [image_masks[:, i] for i in range(cameras)]
            return m.sample_actions(images, masks, lang_tokens, lang_masks, *rest[:-1], noise=rest[-1])

        return graph_module(self.model, chunk, "SampleLoop")

    # --- what each graph reads and writes ---

    def _step_specs(self) -> list[dict]:
        return [self._state_spec()] if self.state_in_denoise else []

    def kv_shape(self, prefix_len: int) -> list:
        return ["batch", self.kv_heads, prefix_len, self.head_dim]

    def prefix_inputs_spec(self) -> list[dict]:
        text = ("the prompt's token ids (PaliGemma tokenizer, padded to tokenizer_max_length)" if self.type == "pi0" else
                "the prompt 'Task: ..., State: <the state in 256 bins>;' as token ids (PaliGemma tokenizer, padded)")
        return self._observation_specs("PI0Policy._preprocess_images", text)

    # --- random inputs (the export's example and check inputs) ---

    def random_prefix_inputs(self, batch: int, seed: int) -> dict[str, np.ndarray]:
        return self._random_observation(batch, seed)[1]

    def random_step_inputs(self, batch: int, seed: int) -> dict[str, np.ndarray]:
        if not self.state_in_denoise:
            return {}
        rng = np.random.default_rng([seed, 1])
        return {"state": rng.standard_normal((batch, int(self.config.max_state_dim)), dtype=np.float32)}
