"""A policy's own vocabulary: chosen from its demonstrations, carried by the checkpoint, the ONNX
export and every compiled model, and used by the runtime instead of runtime/vocab.txt."""

from __future__ import annotations

import numpy as np
import onnx

from qvla_compiler import QuantConfig, compile_model, load_calibration_buffer, load_model, save_model
from qvla_compiler.models import export as vla_export
from qvla_compiler.models.train import vocabulary_for
from qvla_compiler.runtime.envs import SUITES, suite_instructions
from qvla_compiler.runtime.policy import OnnxPolicy
from qvla_compiler.runtime.tokenizer import SPECIAL_TOKENS, UNK_ID, VOCAB_METADATA_KEY, default_tokenizer
from test_model import random_model, tiny_config

# Meta-World MT10's instructions (runtime/envs/metaworld_mt10.py), written out: no metaworld import
MT10_INSTRUCTIONS = ["reach the goal", "push the puck to the goal", "pick up the puck and place it at the goal",
                     "open the door", "open the drawer", "close the drawer", "press the button from the top",
                     "insert the peg into the hole from the side", "open the window", "close the window"]


def observation(rng) -> dict:
    return {"image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "state": rng.standard_normal(8).astype(np.float32)}


def test_tabletop_demonstrations_keep_the_shipped_vocabulary_and_others_get_their_own():
    tabletop = [text for s in SUITES for text in suite_instructions(s)]
    assert vocabulary_for(tabletop) == ()
    vocab = vocabulary_for(MT10_INSTRUCTIONS)
    assert vocab[:2] == SPECIAL_TOKENS and {"drawer", "peg", "window"} <= set(vocab)
    assert any(default_tokenizer().encode(t, 20).tolist().count(UNK_ID) for t in MT10_INSTRUCTIONS)


def test_a_policy_vocabulary_survives_export_and_compile_and_the_runtime_uses_it(tmp_path):
    vocab = vocabulary_for(MT10_INSTRUCTIONS)
    model = random_model(tiny_config(vocab_size=len(vocab), vocab=vocab))
    exported = tmp_path / "mt10.onnx"
    vla_export.export_checked(model, exported)  # also checks ORT against PyTorch
    meta = {p.key: p.value for p in onnx.load(str(exported)).metadata_props}
    assert meta[VOCAB_METADATA_KEY].splitlines() == list(vocab)

    rng = np.random.default_rng(0)
    feeds = [OnnxPolicy(exported).feeds(observation(rng), text, np.zeros((4, 4), np.float32))
             for text in MT10_INSTRUCTIONS]
    np.savez(tmp_path / "buffer.npz", **{k: np.concatenate([f[k] for f in feeds]) for k in feeds[0]})
    loaded = load_model(exported)
    compiled = compile_model(loaded, load_calibration_buffer(tmp_path / "buffer.npz", loaded), QuantConfig(bits="w8a8"))
    save_model(compiled.model, tmp_path / "mt10.w8a8.onnx")

    for path in (exported, tmp_path / "mt10.w8a8.onnx"):
        policy = OnnxPolicy(path)
        assert policy.tokenizer.vocab == list(vocab)
        tokens = policy.feeds(observation(rng), "open the drawer", np.zeros((4, 4), np.float32))["tokens"][0]
        assert tokens.tolist() == model.cfg.tokenizer.encode("open the drawer", model.cfg.max_tokens).tolist()
        assert UNK_ID not in tokens.tolist()


def test_a_model_without_a_vocabulary_of_its_own_uses_the_shipped_one(tmp_path):
    model = random_model(tiny_config())
    vla_export.export_onnx(model, tmp_path / "tabletop.onnx")
    assert VOCAB_METADATA_KEY not in {p.key for p in onnx.load(str(tmp_path / "tabletop.onnx")).metadata_props}
    assert OnnxPolicy(tmp_path / "tabletop.onnx").tokenizer is default_tokenizer()
