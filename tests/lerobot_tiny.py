"""Tiny LeRobot policy folders (SmolVLA, pi0, pi0.5) and a tiny LeRobotDataset, made offline (tests/test_lerobot.py).

- ``make_vlm(folder)``: a SmolVLM config (2 text layers 64 wide, one 32-wide vision layer over 64x64
  images, pixel shuffle 2: 4 tokens an image) and a word-level tokenizer over the bundled
  vocabulary (runtime/vocab.txt) plus SmolVLM's image tokens: what ``vlm_model_name`` names.
- ``make_policy(folder, vlm)``: a SmolVLAPolicy of that VLM initialised at random (norm weights
  jittered so they differ), saved with ``save_pretrained``.
- ``make_pi(folder, kind, tokenizer, stats)``: a PI0Policy / PI05Policy at tiny widths (``tiny_pi``:
  PaliGemma 2 layers 64 wide, SigLIP 1 layer 32 wide over 28x28 images (4 tokens), expert 2 layers
  32 wide, the tokenizer's vocabulary), saved with ``save_pretrained`` beside its preprocessor and
  postprocessor (what lerobot-train saves; the tokenizer a local folder, the stats the dataset's).
  LeRobot's pi configs only name the two full-size Gemma variants, so ``tiny_pi`` must be active
  whenever the folder is read as well (tests/test_lerobot.py wraps the export in it).
- ``make_dataset(root)``: a LeRobotDataset made with LeRobot's own ``create`` API: 3 episodes of 8
  frames from the bundled calibration buffer (rendered frames of the bundled suites, their state
  and instruction), images stored as PNG (``videos=True``: as AV1 videos, LeRobot's default encoding),
  actions a fixed function of the state.
"""

from __future__ import annotations

import contextlib
import io
import types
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


PI_IMAGE, PI_VOCAB_EXTRA = 28, [str(i) for i in range(256)] + ["Task", "State", "Action", ":", ",", ";"]


def make_tokenizer(folder: Path, extra=()) -> Path:
    """A word-level tokenizer over the bundled vocabulary (runtime/vocab.txt) and ``extra``, saved to ``folder``."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from qvla_compiler.runtime.tokenizer import VOCAB_PATH

    vocab = {w: i for i, w in enumerate(dict.fromkeys(["<pad>", "<unk>", *VOCAB_PATH.read_text().split(), *extra]))}
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=core, pad_token="<pad>", unk_token="<unk>").save_pretrained(folder)
    return folder


@contextlib.contextmanager
def tiny_pi(vocab: int):
    """While active, LeRobot's pi0 / pi0.5 build at the tiny widths above (their configs' two Gemma variants
    shrunk, SigLIP shrunk, a ``vocab``-row embedding)."""
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi05 import modeling_pi05

    from qvla_compiler.models.openpi_gemma import install_openpi_gemma

    install_openpi_gemma()
    sizes = {"gemma_2b": dict(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=32),
             "gemma_300m": dict(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=32)}
    saved = []
    for mod in (modeling_pi0, modeling_pi05):
        real_paligemma, real_gemma = mod.PaliGemmaForConditionalGeneration, mod.GemmaForCausalLM

        def paligemma(config, real=real_paligemma):
            v = config.vision_config
            v.hidden_size, v.intermediate_size, v.num_hidden_layers, v.num_attention_heads = 32, 64, 1, 2
            v.projection_dim = config.text_config.hidden_size
            config.text_config.vocab_size = vocab
            return real(config=config)

        def gemma(config, real=real_gemma):
            config.vocab_size = vocab
            return real(config=config)

        saved.append((mod, mod.get_gemma_config, real_paligemma, real_gemma))
        mod.get_gemma_config = lambda variant, mod=mod: mod.GemmaConfig(**sizes[variant])
        mod.PaliGemmaForConditionalGeneration, mod.GemmaForCausalLM = paligemma, gemma
    try:
        yield
    finally:
        for mod, config, real_paligemma, real_gemma in saved:
            mod.get_gemma_config = config
            mod.PaliGemmaForConditionalGeneration, mod.GemmaForCausalLM = real_paligemma, real_gemma


def make_pi(folder: Path, kind: str, tokenizer: Path, stats: dict, seed: int = 0) -> Path:
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor import TokenizerProcessorStep, tokenizer_processor
    from transformers import AutoTokenizer

    from qvla_compiler.runtime.lerobot_env import patched

    if kind == "pi0":
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy as Policy
    else:
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy as Policy
    config = Config(chunk_size=6, n_action_steps=6, num_inference_steps=3, max_state_dim=16, max_action_dim=8,
                    image_resolution=(PI_IMAGE, PI_IMAGE), tokenizer_max_length=12 if kind == "pi0" else 32,
                    dtype="float32", device="cpu",
                    input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
                                    "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
                    output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))})
    vocab = len(AutoTokenizer.from_pretrained(str(tokenizer)))
    torch.manual_seed(seed)
    with tiny_pi(vocab), contextlib.redirect_stdout(io.StringIO()):
        policy = Policy(config)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # random init leaves every norm at zero scale: jitter them
        for name, param in policy.named_parameters():
            if "norm" in name:
                param.add_(torch.randn(param.shape, generator=gen) * 0.1)
    policy.save_pretrained(folder)
    # the pi processors name the hub's PaliGemma tokenizer: built with the local one, saved naming it
    local = AutoTokenizer.from_pretrained(str(tokenizer))
    with patched(tokenizer_processor, "AutoTokenizer", types.SimpleNamespace(from_pretrained=lambda *a, **k: local)):
        pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for step in pre.steps:
        if isinstance(step, TokenizerProcessorStep):
            step.tokenizer_name = str(tokenizer)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder



def make_dataset(root: Path, repo_id: str = "local/qvla-tiny", videos: bool = False) -> Path:
    import contextlib
    import io

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qvla_compiler.models.bundle_calib import DEFAULT_CALIBRATION as CALIB_PATH
    from qvla_compiler.runtime.tokenizer import default_tokenizer

    bundled = np.load(CALIB_PATH)
    tokenizer = default_tokenizer()
    features = {IMAGE_KEY: {"dtype": "video" if videos else "image", "shape": (IMAGE, IMAGE, 3), "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
                "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}}
    with contextlib.redirect_stderr(io.StringIO()):
        dataset = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=videos)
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


def compile_w4a8(model: Path, buffer: Path, out: Path) -> dict:
    """qvla-compile --bits w4a8 in a subprocess; its report."""
    import json
    import subprocess
    import sys

    report = out.with_suffix(".report.json")
    run = subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(model), "--calib", str(buffer), "-o", str(out),
                          "--bits", "w4a8", "--report", str(report)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(report.read_text())
