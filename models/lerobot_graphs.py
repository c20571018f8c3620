"""The graphs a deployment of a LeRobot flow-matching policy runs, as nn.Modules, and what each input is.

SmolVLA (LeRobot's ``VLAFlowMatching``):

- ``prefix``: the observation through the VLM once per chunk (``embed_prefix`` + the VLM pass that
  fills the K/V cache, as ``sample_actions`` runs it). Inputs ``image_0`` .. ``image_{C-1}``,
  ``image_masks``, ``lang_tokens``, ``lang_masks``, ``state``; outputs ``prefix_pad_mask`` and each
  VLM layer's ``past_k_i`` / ``past_v_i``.
- ``denoise``: one step of the action expert (``denoise_step``) given the prefix K/V. Inputs
  ``x_t``, ``timestep``, ``prefix_pad_mask``, ``past_k_0``, ``past_v_0``, ...; output ``v_t``. The
  sampling loop around it (``sample_actions``): x = noise; for step s in 0..N-1, t = 1 - s/N,
  x = x - v_t(x, t) / N.
- ``chunk``: ``sample_actions`` whole, the N steps unrolled (``qvla-export --unroll N``). Inputs
  the prefix's and ``noise``; output ``actions``.

Actions and state are in the policy's normalized units, padded to ``max_action_dim`` /
``max_state_dim``; the runner (runtime/lerobot_runner.py) runs LeRobot's own pre- and
post-processing around the graphs.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

FLOAT, BOOL, INT64 = "float32", "bool", "int64"


def graph_module(model, body, name: str):
    """An eval nn.Module holding ``model`` (as ``.model``: the module paths of the export's name scopes)
    whose forward(*args) is ``body(model, *args)``."""
    class Graph(nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, *args):
            return body(self.model, *args)

    Graph.__name__ = Graph.__qualname__ = name
    return Graph().eval()


def _spec(name: str, shape: list, dtype: str, what: str) -> dict:
    return {"name": name, "shape": shape, "dtype": dtype, "what": what}


class FlowMatchingGraphs:
    """What the graphs of every LeRobot flow-matching policy share: the K/V names, the action specs,
    the observation part of the prefix inputs and the random inputs. A subclass sets ``config``,
    ``cameras``, ``image_hw``, ``lang_len``, ``vocab``, ``layers``, ``kv_source`` and ``kv_shape``."""

    def kv_names(self) -> list[str]:
        return [f"past_{n}_{i}" for i in range(self.layers) for n in ("k", "v")]

    def _observation_specs(self, image_what: str, text_what: str) -> list[dict]:
        h, w = self.image_hw
        specs = [_spec(f"image_{i}", ["batch", 3, h, w], FLOAT,
                       f"camera {key}: resized with padding to {h}x{w} and scaled to [-1, 1] ({image_what})")
                 for i, key in enumerate(self.config.image_features)]
        return specs + [
            _spec("image_masks", ["batch", self.cameras], BOOL, "per camera: present (an empty camera is False)"),
            _spec("lang_tokens", ["batch", self.lang_len], INT64, text_what),
            _spec("lang_masks", ["batch", self.lang_len], BOOL, "True on real tokens, False on padding"),
        ]

    def _state_spec(self) -> dict:
        return _spec("state", ["batch", int(self.config.max_state_dim)], FLOAT,
                     "observation.state normalized by the policy's preprocessor, zero-padded to max_state_dim")

    def _step_specs(self) -> list[dict]:
        """The specs of random_step_inputs."""
        return []

    def prefix_outputs_spec(self, prefix_len: int) -> list[dict]:
        kv = [_spec(name, self.kv_shape(prefix_len), FLOAT,
                    f"{self.kv_source} layer {name.rsplit('_', 1)[1]} {'keys' if '_k_' in name else 'values'} of the prefix")
              for name in self.kv_names()]
        return [_spec("prefix_pad_mask", ["batch", prefix_len], BOOL, "which prefix positions are real"), *kv]

    def denoise_inputs_spec(self, prefix_len: int) -> list[dict]:
        chunk, dim = int(self.config.chunk_size), int(self.config.max_action_dim)
        return [*self._step_specs(),
                _spec("x_t", ["batch", chunk, dim], FLOAT, "the noisy action chunk at this step (the noise at the first)"),
                _spec("timestep", ["batch"], FLOAT, "flow time t of this step, 1 at the first, 1/N at the last"),
                *self.prefix_outputs_spec(prefix_len)]

    def chunk_inputs_spec(self) -> list[dict]:
        chunk, dim = int(self.config.chunk_size), int(self.config.max_action_dim)
        return [*self.prefix_inputs_spec(), *self._step_specs(),
                _spec("noise", ["batch", chunk, dim], FLOAT, "the start noise x_1 ~ N(0, 1)")]

    def action_spec(self, name: str) -> dict:
        chunk, dim = int(self.config.chunk_size), int(self.config.max_action_dim)
        what = ("the velocity v_t; the next x is x_t - v_t / N" if name == "v_t" else
                "the action chunk in normalized units, padded to max_action_dim (the runner unpads and unnormalizes)")
        return _spec(name, ["batch", chunk, dim], FLOAT, what)

    def _random_observation(self, batch: int, seed: int) -> tuple[np.random.Generator, dict[str, np.ndarray]]:
        rng = np.random.default_rng(seed)
        h, w = self.image_hw
        inputs = {f"image_{i}": rng.uniform(-1, 1, (batch, 3, h, w)).astype(np.float32) for i in range(self.cameras)}
        inputs["image_masks"] = np.ones((batch, self.cameras), dtype=bool)
        inputs["lang_tokens"] = rng.integers(0, self.vocab, (batch, self.lang_len), dtype=np.int64)
        lang_masks = np.ones((batch, self.lang_len), dtype=bool)
        lang_masks[:, self.lang_len - max(1, self.lang_len // 4):] = False  # a padded tail
        inputs["lang_masks"] = lang_masks
        return rng, inputs

    def random_step_inputs(self, batch: int, seed: int) -> dict[str, np.ndarray]:
        """What the denoise and chunk graphs read beside the prefix's outputs and x_t / noise."""
        return {}

    def random_noise(self, batch: int, seed: int) -> np.ndarray:
        shape = (batch, int(self.config.chunk_size), int(self.config.max_action_dim))
        return np.random.default_rng(seed).standard_normal(shape, dtype=np.float32)


class SmolVLAGraphs(FlowMatchingGraphs):
    """SmolVLA's three graphs over ``model`` (a VLAFlowMatching, float32, eval); ``cameras``: how many
    images the graphs take (default: the config's image features, its empty cameras included)."""

    type = "smolvla"
    kv_source = "VLM"
    steps_field = "num_steps"  # the config field sample_actions reads
    state_enters = "the prefix graph's state input (a prefix token)"
    # SmolVLM's get_image_features keeps the images that are not all zeros (boolean indexing by value):
    # torch.export specializes the batch of every graph that embeds images, so they are exported at batch 1
    fixed_batch = ("prefix", "chunk")

    def __init__(self, model, cameras: int | None = None):
        self.model = model
        self.config = model.config
        self.cameras = len(self.config.image_features) if cameras is None else int(cameras)
        width, height = self.config.resize_imgs_with_padding
        self.image_hw = (int(height), int(width))
        self.lang_len = int(self.config.tokenizer_max_length)
        text = model.vlm_with_expert.config.text_config
        self.kv_heads, self.head_dim = int(text.num_key_value_heads), int(text.head_dim)
        self.layers = int(model.vlm_with_expert.num_vlm_layers)
        self.vocab = int(text.vocab_size)
        self.steps = int(self.config.num_steps)

    # --- the modules ---

    def prefix_module(self):
        from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks  # optional: the lerobot extra

        cameras = self.cameras

        def prefix(m, *args):
            images, (image_masks, lang_tokens, lang_masks, state) = list(args[:cameras]), args[cameras:]
            masks = [image_masks[:, i] for i in range(cameras)]
            embs, pad_masks, att_masks = m.embed_prefix(images, masks, lang_tokens, lang_masks, state=state)
            att_2d = make_att_2d_masks(pad_masks, att_masks)
            positions = torch.cumsum(pad_masks, dim=1) - 1
            _, cache = m.vlm_with_expert.forward(attention_mask=att_2d, position_ids=positions, past_key_values=None,
                                                 inputs_embeds=[embs, None], use_cache=True, fill_kv_cache=True)
            kv = [t for i in range(len(cache)) for t in (cache[i]["key_states"], cache[i]["value_states"])]
            return (pad_masks, *kv)

        return graph_module(self.model, prefix, "Prefix")

    def denoise_module(self):
        """One denoise step given every VLM layer's K/V (B, P, KV heads, head dim)."""

        def denoise(m, x_t, timestep, prefix_pad_mask, *kv):
            cache = {i: {"key_states": kv[2 * i], "value_states": kv[2 * i + 1]} for i in range(len(kv) // 2)}
            return m.denoise_step(prefix_pad_masks=prefix_pad_mask, past_key_values=cache, x_t=x_t, timestep=timestep)

        return graph_module(self.model, denoise, "DenoiseStep")

    def chunk_module(self):
        """sample_actions whole (config.num_steps Euler steps, unrolled by the export)."""
        cameras = self.cameras

        def chunk(m, *args):
            images, (image_masks, lang_tokens, lang_masks, state, noise) = list(args[:cameras]), args[cameras:]
            masks = [image_masks[:, i] for i in range(cameras)]
            return m.sample_actions(images, masks, lang_tokens, lang_masks, state, noise=noise)

        return graph_module(self.model, chunk, "SampleLoop")

    # --- what each graph reads and writes ---

    def kv_shape(self, prefix_len: int) -> list:
        return ["batch", prefix_len, self.kv_heads, self.head_dim]

    def prefix_inputs_spec(self) -> list[dict]:
        text = f"the task's token ids ({self.config.vlm_model_name} tokenizer, padded to tokenizer_max_length)"
        return [*self._observation_specs("SmolVLAPolicy.prepare_images", text), self._state_spec()]

    # --- random inputs (the export's example and check inputs) ---

    def random_prefix_inputs(self, batch: int, seed: int) -> dict[str, np.ndarray]:
        rng, inputs = self._random_observation(batch, seed)
        inputs["state"] = rng.standard_normal((batch, int(self.config.max_state_dim)), dtype=np.float32)
        return inputs
