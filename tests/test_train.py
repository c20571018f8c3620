"""qvla-train: a tiny run on synthetic demonstrations trains, checkpoints and resumes exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from qvla_compiler.models import train as vla_train
from qvla_compiler.models.vla import load_checkpoint

TINY = json.dumps(dict(vision_dim=32, vision_layers=1, vision_heads=2, vision_mlp=64, vision_stem=8,
                       llm_dim=32, llm_layers=1, llm_heads=2, llm_mlp=64, dit_dim=32, dit_blocks=2,
                       dit_heads=2, dit_mlp=64))


def write_demos(folder, name: str, episodes: int = 3, steps: int = 12, seed: int = 0,
                instruction: str = "pick the left cube and put it on the plate") -> None:
    """A demonstration file in models/demos.py's format, with random content."""
    rng = np.random.default_rng(seed)
    n = episodes * steps
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / f"{name}.npz",
             image=rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8),
             wrist=rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8),
             state=rng.normal(size=(n, 8)).astype(np.float32),
             action=rng.normal(size=(n, 4)).astype(np.float32),
             trainable=rng.random(n) > 0.2,
             goal_pos=rng.normal(size=(n, 6)).astype(np.float32),
             episode=np.repeat(np.arange(episodes), steps).astype(np.int32),
             step=np.tile(np.arange(steps), episodes).astype(np.int32),
             instructions=np.asarray([instruction] * episodes))


def run_train(data, run, steps: int) -> int:
    return vla_train.main(["--data", *map(str, data), "--run", str(run), "--steps", str(steps),
                           "--batch", "4", "--flow-samples", "2", "--warmup", "2", "--threads", "1",
                           "--save-every", "2", "--log-every", "1", "--keep-every", "0", "--config", TINY])


def test_resumed_run_equals_uninterrupted_run(tmp_path, monkeypatch):
    data = tmp_path / "demos"
    write_demos(data, "spatial")
    assert run_train([data], tmp_path / "straight", 6) == 0

    saves = []
    real_save = vla_train.save_checkpoint

    def killed_between_the_final_writes(*args, **kw):  # dies after policy.pt at step 6, before last.pt
        real_save(*args, **kw)
        saves.append(kw.get("step"))
        if len(saves) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(vla_train, "save_checkpoint", killed_between_the_final_writes)
    with pytest.raises(KeyboardInterrupt):
        run_train([data], tmp_path / "resumed", 6)
    monkeypatch.setattr(vla_train, "save_checkpoint", real_save)
    assert saves == [2, 4, 6]
    assert torch.load(tmp_path / "resumed" / "last.pt", weights_only=False)["step"] == 4
    assert run_train([data], tmp_path / "resumed", 6) == 0
    log = (tmp_path / "resumed" / "train.log").read_text()
    assert "resumed from" in log and "done at step 6" in log
    a = load_checkpoint(tmp_path / "straight" / "policy.pt").state_dict()
    b = load_checkpoint(tmp_path / "resumed" / "policy.pt").state_dict()
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    last = torch.load(tmp_path / "resumed" / "last.pt", weights_only=False)
    assert last["step"] == 6 and last["elapsed"] > 0


def test_several_data_folders_are_one_dataset(tmp_path):
    write_demos(tmp_path / "demos", "spatial", episodes=2, seed=0)
    write_demos(tmp_path / "dagger1", "spatial_dagger1", episodes=3, seed=1)
    assert run_train([tmp_path / "demos", tmp_path / "dagger1"], tmp_path / "run", 1) == 0
    assert "data: 2 files, 5 episodes" in (tmp_path / "run" / "train.log").read_text()


def test_missing_data_folder_is_a_one_line_error(tmp_path, capsys):
    write_demos(tmp_path / "demos", "spatial")
    assert run_train([tmp_path / "demos", tmp_path / "nope"], tmp_path / "run", 1) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "demonstration folder not found" in err and "nope" in err
    assert not (tmp_path / "run").exists()


def test_training_lowers_the_flow_matching_loss(tmp_path):
    """30 steps on a 4-step dataset: the loss must fall (the loop really learns)."""
    data = tmp_path / "demos"
    write_demos(data, "spatial", episodes=1, steps=4)
    assert vla_train.main(["--data", str(data), "--run", str(tmp_path / "run"), "--steps", "30",
                           "--batch", "4", "--flow-samples", "2", "--warmup", "1", "--lr", "3e-3",
                           "--threads", "1", "--log-every", "10", "--keep-every", "0", "--config", TINY]) == 0
    losses = [float(line.split(" loss ")[1].split()[0])
              for line in (tmp_path / "run" / "train.log").read_text().splitlines() if " loss " in line]
    assert len(losses) == 3 and losses[-1] < 0.7 * losses[0], losses


def test_demonstrations_with_words_beyond_the_shipped_vocabulary_train_a_policy_with_its_own(tmp_path):
    write_demos(tmp_path / "mt10", "mt10", instruction="insert the peg into the hole from the side")
    assert run_train([tmp_path / "mt10"], tmp_path / "run", 2) == 0
    cfg = load_checkpoint(tmp_path / "run" / "policy.pt").cfg
    assert {"peg", "hole", "side"} <= set(cfg.vocab) and cfg.vocab_size == len(cfg.vocab)
    assert 1 not in cfg.tokenizer.encode("insert the peg into the hole from the side", cfg.max_tokens)  # no <unk>
    write_demos(tmp_path / "tabletop", "spatial")
    assert run_train([tmp_path / "tabletop"], tmp_path / "run2", 2) == 0
    assert load_checkpoint(tmp_path / "run2" / "policy.pt").cfg.vocab == ()  # runtime/vocab.txt


def test_demonstrations_collected_task_by_task_merge_to_the_suite_collected_at_once():
    from qvla_compiler.models.demos import collect_suite, merge

    whole = collect_suite("goal", 1, tasks=[0, 1])
    apart = merge([collect_suite("goal", 1, tasks=[t]) for t in (0, 1)])
    assert whole.keys() == apart.keys()
    for k in whole:
        np.testing.assert_array_equal(whole[k], apart[k], err_msg=k)
    assert whole["episode"].max() == 1 and set(whole["task"]) == {0, 1}


def test_a_warm_start_adding_the_wrist_view_keeps_every_weight_and_grows_the_prefix(tmp_path):
    """--init from a front-view policy into a two-view run: every tensor loads, and the backbone's
    position embedding gains the wrist rows, copied from the front rows (plus init-scale noise)."""
    data = tmp_path / "demos"
    write_demos(data, "spatial")
    assert run_train([data], tmp_path / "front", 2) == 0
    assert vla_train.main(["--data", str(data), "--run", str(tmp_path / "both"), "--steps", "1", "--lr", "0", "--batch", "4",
                           "--threads", "1", "--keep-every", "0", "--config", TINY, "--wrist",
                           "--init", str(tmp_path / "front" / "policy.pt")]) == 0
    log = (tmp_path / "both" / "train.log").read_text()
    front, both = load_checkpoint(tmp_path / "front" / "policy.pt"), load_checkpoint(tmp_path / "both" / "policy.pt")
    own = both.state_dict()
    assert f"initialised {len([k for k in own if not k.startswith(('state_', 'action_'))])}/{len(own)} tensors" in log
    n = front.cfg.num_patches
    old, new = front.llm.pos_embed.detach(), both.llm.pos_embed.detach()
    assert new.shape[1] == old.shape[1] + n and both.cfg.use_wrist and not front.cfg.use_wrist
    torch.testing.assert_close(new[:, :n], old[:, :n], rtol=0, atol=0)
    torch.testing.assert_close(new[:, 2 * n:], old[:, n:], rtol=0, atol=0)
    assert 0 < (new[:, n:2 * n] - old[:, :n]).std() < 0.05
