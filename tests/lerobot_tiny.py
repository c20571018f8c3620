"""A tiny LeRobot SmolVLA policy folder and a tiny LeRobotDataset, made offline (tests/test_lerobot.py).

- ``make_vlm(folder)``: a SmolVLM config (2 text layers 64 wide, one 32-wide vision layer over 64x64
  images, pixel shuffle 2: 4 tokens an image) and a word-level tokenizer over the bundled
  vocabulary (runtime/vocab.txt) plus SmolVLM's image tokens: what ``vlm_model_name`` names.
- ``make_policy(folder, vlm)``: a SmolVLAPolicy of that VLM initialised at random (norm weights
  jittered so they differ), saved with ``save_pretrained``.
- ``make_dataset(root)``: a LeRobotDataset made with LeRobot's own ``create`` API: 3 episodes of 8
  frames from the bundled calibration buffer (rendered frames of the bundled suites, their state
  and instruction), images stored as PNG (no video), actions a fixed function of the state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

STATE_DIM, ACTION_DIM, IMAGE = 8, 4, 64
EPISODES, FRAMES = 3, 8
IMAGE_KEY = "observation.images.top"
SPECIAL = ["<fake_token_around_image>", "<global-img>", "<image>", "<end_of_utterance>"]


def make_vlm(folder: Path) -> Path:
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, SmolVLMConfig

    from qvla_compiler.runtime.tokenizer import VOCAB_PATH

    words = VOCAB_PATH.read_text().split() + SPECIAL
    vocab = {w: i for i, w in enumerate(dict.fromkeys(words))}
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=core, pad_token="<pad>", unk_token="<unk>",
        extra_special_tokens={"fake_image_token": SPECIAL[0], "global_image_token": SPECIAL[1], "image_token": SPECIAL[2]})
    tokenizer.save_pretrained(folder)
    config = SmolVLMConfig(
        text_config=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                         num_key_value_heads=2, head_dim=16, vocab_size=len(vocab), rms_norm_eps=1e-5,
                         rope_theta=100000.0, max_position_embeddings=512, hidden_act="silu", tie_word_embeddings=False),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           patch_size=16, image_size=IMAGE, num_channels=3),
        scale_factor=2, image_token_id=vocab["<image>"])
    config.save_pretrained(folder)
    return folder


def make_policy(folder: Path, vlm: Path, seed: int = 0, **overrides) -> Path:
    import contextlib
    import io

    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from qvla_compiler.runtime.lerobot_env import smolvla_processor_as_tokenizer

    kwargs = dict(vlm_model_name=str(vlm), num_vlm_layers=2, chunk_size=6, n_action_steps=6, num_steps=3,
                  max_state_dim=16, max_action_dim=8, resize_imgs_with_padding=(IMAGE, IMAGE),
                  tokenizer_max_length=8, device="cpu",
                  input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
                                  "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
                  output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))})
    kwargs.update(overrides)
    torch.manual_seed(seed)
    with smolvla_processor_as_tokenizer(), contextlib.redirect_stdout(io.StringIO()):
        policy = SmolVLAPolicy(SmolVLAConfig(**kwargs))
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # random init leaves every norm at ones: jitter them (bench/real_graphs does the same)
        for module in policy.modules():
            if "norm" in type(module).__name__.lower():
                for param in module.parameters(recurse=False):
                    param.add_(torch.randn(param.shape, generator=gen) * 0.1)
    policy.save_pretrained(folder)
    return folder


def make_dataset(root: Path, repo_id: str = "local/qvla-tiny") -> Path:
    import contextlib
    import io

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qvla_compiler.models.bundle_calib import DEFAULT_CALIBRATION as CALIB_PATH
    from qvla_compiler.runtime.tokenizer import default_tokenizer

    bundled = np.load(CALIB_PATH)
    tokenizer = default_tokenizer()
    features = {IMAGE_KEY: {"dtype": "image", "shape": (IMAGE, IMAGE, 3), "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
                "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}}
    with contextlib.redirect_stderr(io.StringIO()):
        dataset = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=False)
        for episode in range(EPISODES):
            for i in range(FRAMES):
                k = episode * 16 + i  # 8 of every 16 bundled samples
                image = np.clip(bundled["image"][k].transpose(1, 2, 0) * 255, 0, 255).round().astype(np.uint8)
                state = bundled["state"][k].astype(np.float32)
                dataset.add_frame({IMAGE_KEY: image, "observation.state": state,
                                   "action": np.tanh(state[:ACTION_DIM] + 0.1 * i).astype(np.float32),
                                   "task": tokenizer.decode(bundled["tokens"][k])})
            dataset.save_episode()
        dataset.finalize()
    return root
