"""The bundled VLA policy: size budget, tokenizer, ONNX export parity, policy I/O contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from qvla_compiler.models import bundle_calib
from qvla_compiler.models import export as vla_export
from qvla_compiler.models.vla import VLA, VLAConfig, load_checkpoint, save_checkpoint
from qvla_compiler.runtime.contract import CHUNK, EXECUTE, policy_inputs
from qvla_compiler.runtime.tokenizer import PAD_ID, UNK_ID, Tokenizer, default_tokenizer, words

ort = pytest.importorskip("onnxruntime")

BUNDLED = Path(vla_export.DEFAULT_CHECKPOINT)
# every bundled policy (the tabletop one; MT10's once trained) with its file budget and its buffer
BUDGETS = {"tabletop": 35 * 2**20, "mt10": 15 * 2**20}
BUNDLES = [pytest.param(checkpoint, BUDGETS[suite], buffer.name, id=suite)
           for suite, (checkpoint, buffer, _) in bundle_calib.BUNDLED.items()]
MAX_PARAMS = 8_000_000


def tiny_config(**kw) -> VLAConfig:
    base = dict(vocab_size=len(default_tokenizer()), vision_dim=32, vision_layers=1, vision_heads=2,
                vision_mlp=64, llm_dim=32, llm_layers=2, llm_heads=2, llm_mlp=64, dit_dim=32,
                dit_blocks=2, dit_heads=2, dit_mlp=64, horizon=4)
    base.update(kw)
    return VLAConfig(**base)


def random_model(cfg: VLAConfig, seed: int = 0) -> VLA:
    """Randomly initialised model with a non-trivial output head and normalisation constants."""
    torch.manual_seed(seed)
    model = VLA(cfg)
    torch.nn.init.normal_(model.dit.action_out.weight, std=0.2)
    g = torch.Generator().manual_seed(seed)
    model.set_normalization(torch.randn(cfg.state_dim, generator=g) * 0.1,
                            torch.rand(cfg.state_dim, generator=g) + 0.5,
                            torch.randn(cfg.action_dim, generator=g) * 0.1,
                            torch.rand(cfg.action_dim, generator=g) * 0.3 + 0.2)
    return model.eval()


# ----- size budget ---------------------------------------------------------------------------

def test_default_config_within_parameter_budget():
    model = VLA(VLAConfig(vocab_size=len(default_tokenizer())))
    n = model.num_parameters()
    assert 4_000_000 <= n <= MAX_PARAMS, n
    cfg = model.cfg
    assert cfg.llm_layers >= 4 and cfg.dit_blocks >= 4
    assert min(cfg.vision_dim, cfg.llm_dim, cfg.dit_dim) >= 128


@pytest.mark.parametrize("checkpoint,budget,buffer", BUNDLES)
def test_bundled_checkpoint_budget(checkpoint, budget, buffer):
    if not checkpoint.exists():
        pytest.skip(f"no bundled checkpoint {checkpoint.name}")
    assert checkpoint.stat().st_size <= budget
    model = load_checkpoint(checkpoint)
    assert model.num_parameters() <= MAX_PARAMS
    assert model.cfg.horizon == CHUNK and 1 <= EXECUTE <= CHUNK
    assert all(p.dtype == torch.float32 for p in model.state_dict().values() if p.is_floating_point())


def test_bundle_stores_float16_weights_and_float32_normalisation(tmp_path):
    from qvla_compiler.models.bundle import bundle

    model = random_model(tiny_config())
    save_checkpoint(tmp_path / "policy.pt", model, step=7)
    bundle(str(tmp_path / "policy.pt"), str(tmp_path / "vla.pt"))
    stored = torch.load(tmp_path / "vla.pt", weights_only=False)
    params = {n for n, _ in model.named_parameters()}
    assert stored["step"] == 7 and stored["weights_dtype"] == "float16"
    assert all(v.dtype == (torch.float16 if k in params else torch.float32)
               for k, v in stored["state_dict"].items() if v.is_floating_point())
    loaded = load_checkpoint(tmp_path / "vla.pt")
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert b.dtype == a.dtype
        tol = 1e-3 * float(a.abs().max()) if k in params else 0.0
        assert float((a - b).abs().max()) <= tol, k
    assert not list(tmp_path.glob(".*"))  # no temp file left behind


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="divisible"):
        VLAConfig(llm_dim=100, llm_heads=3)
    with pytest.raises(ValueError, match="patch_size"):
        VLAConfig(patch_size=7)


def test_velocity_repeats_cross_attention_kv_over_flow_samples():
    """Training passes one context for several (t, noise) draws: the same as repeating it."""
    model = random_model(tiny_config())
    b, r, cfg = 3, 4, model.cfg
    context = torch.randn(b, cfg.prefix_len, cfg.llm_dim)
    x = torch.randn(b * r, cfg.horizon, cfg.action_dim)
    t = torch.rand(b * r)
    with torch.no_grad():
        once = model.velocity(x, t, context)
        repeated = model.velocity(x, t, context.repeat_interleave(r, 0))
    torch.testing.assert_close(once, repeated, rtol=1e-5, atol=1e-6)


def test_training_attention_kernel_matches_the_exported_math():
    """With autograd on, attention runs through the fused SDPA kernel; the encoder (additive
    attention mask in the backbone) and the velocity must equal the no-grad path that is exported."""
    model = random_model(tiny_config())
    cfg = model.cfg
    g = torch.Generator().manual_seed(1)
    image = torch.rand(2, 3, cfg.image_size, cfg.image_size, generator=g)
    tokens = torch.randint(1, cfg.vocab_size, (2, cfg.max_tokens), generator=g)
    tokens[:, -5:] = PAD_ID  # padded instruction: the backbone's additive mask is exercised
    state = torch.randn(2, cfg.state_dim, generator=g)
    x, t = torch.randn(2, cfg.horizon, cfg.action_dim, generator=g), torch.rand(2, generator=g)
    with torch.no_grad():
        ctx_ref = model.encode(image, tokens, state)
        v_ref = model.velocity(x, t, ctx_ref)
    ctx = model.encode(image, tokens, state)
    v = model.velocity(x, t, ctx)
    assert ctx.requires_grad
    torch.testing.assert_close(ctx, ctx_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(v, v_ref, rtol=1e-5, atol=1e-5)


# ----- tokenizer -----------------------------------------------------------------------------

def suite_instructions_all() -> list[str]:
    envs = pytest.importorskip("qvla_compiler.runtime.envs")
    return [s for suite in envs.SUITES for s in envs.suite_instructions(suite)]


def test_tokenizer_round_trip_covers_every_instruction():
    tok = default_tokenizer()
    for text in suite_instructions_all():
        ids = tok.encode(text, VLAConfig.max_tokens)
        assert ids.dtype == np.int64 and ids.shape == (VLAConfig.max_tokens,)
        assert UNK_ID not in ids, text
        assert tok.decode(ids) == " ".join(words(text))


def test_tokenizer_unknown_words_padding_and_truncation():
    tok = Tokenizer.build(["put the red cube"])
    ids = tok.encode("Put the PURPLE cube!", 6)
    assert ids.tolist()[:4] == [tok.index["put"], tok.index["the"], UNK_ID, tok.index["cube"]]
    assert ids.tolist()[4:] == [PAD_ID, PAD_ID]
    assert tok.decode(ids) == "put the <unk> cube"
    assert tok.encode("put the red cube", 2).tolist() == [tok.index["put"], tok.index["the"]]
    with pytest.raises(ValueError, match="must start"):
        Tokenizer(["put", "<pad>", "<unk>"])


def test_tokenizer_save_load(tmp_path):
    tok = Tokenizer.build(["pick the left cube", "put it in the bin"])
    tok.save(tmp_path / "vocab.txt")
    assert Tokenizer.load(tmp_path / "vocab.txt").vocab == tok.vocab


# ----- ONNX export ---------------------------------------------------------------------------

def run_onnx(path, inputs: dict[str, torch.Tensor]) -> np.ndarray:
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(["actions"], {i.name: inputs[i.name].numpy() for i in sess.get_inputs()})[0]


@pytest.mark.parametrize("legacy", [False, True], ids=["dynamo", "legacy"])
def test_export_matches_pytorch(tmp_path, legacy):
    model = random_model(tiny_config())
    steps = 2  # fewer unrolled DiT copies keep the dynamo export quick; 8/16 steps are tested below
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx", steps=steps, legacy=legacy)
    assert not [p for p in tmp_path.iterdir() if p.name != "vla.onnx"], "temp file left behind"
    ex = vla_export.example_inputs(model, batch=3, seed=5)  # batch differs from the export's 2
    with torch.no_grad():
        ref = model.sample(ex["image"], ex["tokens"], ex["state"], ex["noise"], steps=steps).numpy()
    out = run_onnx(path, ex)
    assert out.shape == (3, model.cfg.horizon, 4)
    assert np.max(np.abs(out - ref)) <= 1e-4 * np.max(np.abs(ref))
    assert np.std(ref) > 1e-3  # a non-trivial output, so the comparison means something
    if not legacy:  # the bytes depend on the model, not on the exporting code's paths and line numbers
        import onnx

        props = {p.key for n in onnx.load(str(path)).graph.node for p in n.metadata_props}
        assert "pkg.torch.onnx.name_scopes" in props and "pkg.torch.onnx.stack_trace" not in props


@pytest.mark.parametrize("steps", [8, 16])
def test_more_euler_steps_export_and_run(tmp_path, steps):
    import onnx

    model = random_model(tiny_config(), seed=steps)
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx", steps=steps, legacy=True)
    ops = [n.op_type for n in onnx.load(path).graph.node]
    cfg = model.cfg
    # one Softmax per attention: vision + LLM layers once, DiT blocks once per Euler step
    assert ops.count("Softmax") == cfg.vision_layers + cfg.llm_layers + cfg.dit_blocks * steps
    assert vla_export.check_onnx(model, path, steps=steps) <= 1e-4


def test_conv_stem_option_exports(tmp_path):
    model = random_model(tiny_config(vision_stem=8))
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx", legacy=True)
    assert vla_export.check_onnx(model, path) <= 1e-4


def test_wrist_view_is_an_extra_input(tmp_path):
    model = random_model(tiny_config(use_wrist=True))
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx", legacy=True)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert sorted(i.name for i in sess.get_inputs()) == ["image", "noise", "state", "tokens", "wrist"]
    assert vla_export.check_onnx(model, path) <= 1e-4


def test_policy_inputs_match_onnx_inputs(tmp_path):
    envs = pytest.importorskip("qvla_compiler.runtime.envs")
    model = random_model(tiny_config(horizon=CHUNK))
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx", legacy=True)
    env = envs.make_env("object")
    obs, info = env.reset(seed=3)
    env.close()
    inputs = policy_inputs(obs, info["instruction"])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    expected = {i.name: i for i in sess.get_inputs() if i.name != "noise"}
    assert sorted(inputs) == sorted(expected)
    np_type = {"tensor(float)": np.float32, "tensor(int64)": np.int64}
    for name, arr in inputs.items():
        assert arr.dtype == np_type[expected[name].type], name
        assert arr.shape[0] == 1
        assert list(arr.shape[1:]) == list(expected[name].shape[1:]), name
    assert inputs["image"].min() >= 0.0 and inputs["image"].max() <= 1.0
    noise = np.zeros((1, CHUNK, 4), np.float32)
    actions = sess.run(["actions"], {**inputs, "noise": noise})[0]
    assert actions.shape == (1, CHUNK, 4) and np.all(np.abs(actions) <= 1.0)


def test_policy_inputs_rejects_bad_observation():
    with pytest.raises(ValueError, match="state"):
        policy_inputs({"image": np.zeros((64, 64, 3), np.uint8)}, "put the red cube on the plate")
    with pytest.raises(ValueError, match="image must be"):
        policy_inputs({"image": np.zeros((64, 64), np.uint8), "state": np.zeros(8)}, "x")


def test_export_cli_errors_and_round_trip(tmp_path, capsys):
    out = tmp_path / "out.onnx"
    assert vla_export.main(["--checkpoint", str(tmp_path / "missing.pt"), "-o", str(out)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err and not out.exists()
    bogus = tmp_path / "bogus.pt"
    torch.save({"weights": 1}, bogus)
    assert vla_export.main(["--checkpoint", str(bogus), "-o", str(out)]) == 1
    assert "not a qvla checkpoint" in capsys.readouterr().err and not out.exists()
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, random_model(tiny_config()))
    assert vla_export.main(["--checkpoint", str(ckpt), "-o", str(out), "--legacy", "--steps", "2"]) == 0
    assert out.exists() and "matches PyTorch" in capsys.readouterr().out


def test_export_failing_its_check_leaves_the_previous_file(tmp_path):
    out = tmp_path / "vla.onnx"
    out.write_bytes(b"previous export")
    model = random_model(tiny_config())
    with pytest.raises(RuntimeError, match="differs from PyTorch"):
        vla_export.export_checked(model, out, steps=1, legacy=True, rtol=-1.0)  # no error passes rtol < 0
    assert out.read_bytes() == b"previous export" and [p.name for p in tmp_path.iterdir()] == ["vla.onnx"]
    assert vla_export.export_checked(model, out, steps=1, legacy=True) <= 1e-4
    run_onnx(out, vla_export.example_inputs(model))  # the checked export replaced it


@pytest.mark.parametrize("checkpoint,budget,buffer", BUNDLES)
def test_bundled_checkpoint_export_matches_pytorch_and_fits_the_bundled_buffer(tmp_path, checkpoint, budget, buffer):
    import onnx_ir as ir

    from qvla_compiler import load_calibration_buffer
    from qvla_compiler.core.hashing import file_sha256

    if not checkpoint.exists():
        pytest.skip(f"no bundled checkpoint {checkpoint.name}")
    model = load_checkpoint(checkpoint)
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx", legacy=True)
    assert vla_export.check_onnx(model, path) <= 1e-4
    # qvla-demo compiles with the bundled buffer only if it was recorded from this checkpoint
    bundled = checkpoint.with_name(buffer)
    assert bundle_calib.bundled_buffer_for(file_sha256(checkpoint), bundled) == bundled, \
        f"{buffer} is not from {checkpoint.name}: python -m qvla_compiler.models.bundle_calib" + \
        (" --suite mt10" if checkpoint == vla_export.MT10_CHECKPOINT else "")
    buffer = load_calibration_buffer(bundled, ir.load(str(path)))
    assert buffer.num_samples == 128


@pytest.mark.slow
@pytest.mark.skipif(not BUNDLED.exists(), reason="no bundled checkpoint")
def test_bundled_checkpoint_dynamo_export_matches_pytorch(tmp_path):
    model = load_checkpoint(BUNDLED)
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx")
    assert vla_export.check_onnx(model, path) <= 1e-4


@pytest.mark.skipif(not BUNDLED.exists(), reason="no bundled checkpoint")
@pytest.mark.parametrize("legacy", [True, False], ids=["torchscript", "dynamo"])
def test_bundled_export_gives_every_unrolled_step_one_copy_of_each_action_linear(tmp_path, legacy):
    """The Euler chain is followed through the output's de-normalisation and clamp
    (clamp(x_N * std + mean)), so the unrolled steps are told apart."""
    import onnx_ir as ir

    from qvla_compiler.passes.find_layer_roles import find_layer_roles

    model = load_checkpoint(BUNDLED)
    path = vla_export.export_onnx(model, tmp_path / "vla.onnx", legacy=legacy)
    action = [l for l in find_layer_roles(ir.load(str(path))) if l.region == "action"]
    per_step = {s: sorted(l.name for l in action if l.step == s) for s in {l.step for l in action}}
    steps = model.cfg.num_steps
    assert sorted(s for s in per_step if s is not None) == list(range(steps))
    assert all(per_step[s] == per_step[0] for s in range(steps)) and len(set(per_step[0])) == len(per_step[0])
    # only the cross-attention K/V over the backbone's features are computed once for every step
    assert all(l.role in ("k", "v") for l in action if l.step is None)
    assert len(action) == steps * len(per_step[0]) + len(per_step.get(None, []))
