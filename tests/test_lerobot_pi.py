"""pi0 and pi0.5 from a saved LeRobot folder: export, calibrate, compile, run, compare (issue 37).

No hub: each policy at tiny widths (tests/lerobot_tiny.py ``tiny_pi``), random weights, saved with
save_pretrained beside its pre/postprocessor (the tokenizer a local folder); the tiny LeRobotDataset
of tests/test_lerobot.py. LeRobot's pi configs name only the full-size Gemma variants, so the export
(the one step that builds the model) runs inside ``tiny_pi``; calibration, compile and the runner
never build the PyTorch model.

Needs the optional packages: pip install -e ".[lerobot]" && pip install --no-deps lerobot==0.4.4
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("lerobot")

from qvla_compiler.runtime.lerobot_env import lerobot_available  # noqa: E402

if lerobot_available():
    pytest.skip(lerobot_available(), allow_module_level=True)

import lerobot_tiny  # noqa: E402

from qvla_compiler.models.export import main as export_main  # noqa: E402
from qvla_compiler.runtime import lerobot_runner as lr  # noqa: E402
from qvla_compiler.runtime.calibrate import main as calib_main  # noqa: E402
from qvla_compiler.runtime.evaluate import main as eval_main  # noqa: E402

FRAMES = 6


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from transformers import AutoTokenizer

    root = tmp_path_factory.mktemp("lerobot-pi")
    dataset = lerobot_tiny.make_dataset(root / "dataset")
    tokenizer = lerobot_tiny.make_tokenizer(root / "tokenizer", lerobot_tiny.PI_VOCAB_EXTRA)
    stats = LeRobotDatasetMetadata("local/qvla-tiny", root=dataset).stats
    return {"root": root, "dataset": dataset, "tokenizer": tokenizer, "stats": stats,
            "vocab": len(AutoTokenizer.from_pretrained(str(tokenizer)))}


@pytest.fixture(scope="module", params=["pi0", "pi05"])
def pi(request, shared):
    kind = request.param
    folder = lerobot_tiny.make_pi(shared["root"] / kind, kind, shared["tokenizer"], shared["stats"])
    out = shared["root"] / f"out-{kind}"
    with lerobot_tiny.tiny_pi(shared["vocab"]):
        assert export_main(["--lerobot", str(folder), "-o", str(out)]) == 0
    return {**shared, "kind": kind, "policy": folder, "out": out,
            "contract": json.loads((out / "contract.json").read_text())}


def test_export_writes_prefix_and_denoise_graphs_with_the_state_where_the_policy_reads_it(pi, capsys):
    contract = pi["contract"]
    prefix, denoise = contract["graphs"]["prefix"], contract["graphs"]["denoise"]
    assert [i["name"] for i in prefix["inputs"]] == ["image_0", "image_masks", "lang_tokens", "lang_masks"]
    assert prefix["inputs"][0]["shape"] == ["batch", 3, 28, 28] and prefix["batch"] == "dynamic"
    names = [i["name"] for i in denoise["inputs"]]
    # pi0: the state is a suffix token of every denoise step; pi0.5: text in the prompt
    assert names[:4] == (["state", "x_t", "timestep", "prefix_pad_mask"] if pi["kind"] == "pi0" else
                         ["x_t", "timestep", "prefix_pad_mask", "past_k_0"])
    kv = [o for o in prefix["outputs"] if o["name"].startswith("past_")]
    assert len(kv) == 4 and kv[0]["shape"] == ["batch", 1, contract["prefix_tokens"], 32]  # 2 layers, 1 KV head
    assert contract["prefix_tokens"] == 4 + (12 if pi["kind"] == "pi0" else 32)  # 4 image tokens + the prompt
    assert prefix["max_rel_error"] < 1e-4 and denoise["max_rel_error"] < 1e-4
    assert contract["sampling"]["steps"] == 3 and contract["action"]["padded_dim"] == 8
    assert ("denoise" in contract["observation"]["state_enters"]) == (pi["kind"] == "pi0")


def test_the_runner_gives_the_lerobot_policys_own_action_chunk(pi):
    """The runner (ORT graphs, the folder's saved processors) equals PI0Policy / PI05Policy's own
    predict_action_chunk on the same observation and noise."""
    import torch
    from lerobot.policies.factory import make_pre_post_processors

    from qvla_compiler.models.lerobot import load_policy

    dataset = lr.open_dataset(pi["dataset"], pi["contract"])
    observation = {k: v for k, v in lr.frame_observation(dataset, 5, pi["contract"]).items() if k != "episode_index"}
    runner = lr.LeRobotRunner(pi["out"], dataset_stats=dataset.meta.stats)
    noise = runner.noise(seed=7)
    ours = runner(observation, noise=noise)
    with lerobot_tiny.tiny_pi(pi["vocab"]):
        policy = load_policy(pi["policy"])
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(pi["policy"]),
                                         dataset_stats=dataset.meta.stats)
    with torch.no_grad():
        theirs = post(policy.predict_action_chunk(pre(observation), noise=torch.from_numpy(noise)[None])).numpy()[0]
    assert ours.shape == (6, 4)
    np.testing.assert_allclose(ours, theirs, atol=1e-4 * max(1.0, float(np.abs(theirs).max())))


def test_calibrated_compiled_w4a8_graphs_run_in_the_runner_close_to_fp32(pi):
    out, buffer = pi["out"], pi["root"] / f"calib-{pi['kind']}" / "calib.npz"
    buffer.parent.mkdir()
    assert calib_main([str(out), "--lerobot-dataset", str(pi["dataset"]), "-o", str(buffer), "--frames", str(FRAMES),
                       "--seed", "3", "--no-progress"]) == 0
    denoise = np.load(buffer.with_name("calib.denoise.npz"))
    assert sorted(denoise.files) == sorted(i["name"] for i in pi["contract"]["graphs"]["denoise"]["inputs"])
    assert denoise["x_t"].shape == (FRAMES * 3, 6, 8)
    reports = {g: lerobot_tiny.compile_w4a8(out / f"{g}.onnx", buffer.with_name(f"calib.{g}.npz"), out / f"{g}.w4a8.onnx")
               for g in ("prefix", "denoise")}
    for graph, report in reports.items():
        census = report["census"]
        assert census["selected"] > 0 and census["on_integer_kernel"] == census["selected"], (graph, census)
    assert {layer["region"] for layer in reports["denoise"]["layers"] if layer["quantized"]} == {"action"}
    assert {layer["region"] for layer in reports["prefix"]["layers"] if layer["quantized"]} == {"llm"}
    result_file = pi["root"] / f"eval-{pi['kind']}.json"
    assert eval_main([str(out), "--lerobot-dataset", str(pi["dataset"]),
                      "--compiled", f"prefix={out / 'prefix.w4a8.onnx'}", "--compiled", f"denoise={out / 'denoise.w4a8.onnx'}",
                      "--calib-json", str(buffer.with_name("calib.json")), "--frames", "6", "--no-progress",
                      "--out", str(result_file)]) == 0
    result = json.loads(result_file.read_text())
    assert 0 < result["action_error"]["relative"] < 0.1


def test_weights_of_another_model_exit_2_naming_the_first_key_that_does_not_fit(pi, tmp_path, capsys):
    """LeRobot's own from_pretrained would print a warning and go on with random weights."""
    other = "pi05" if pi["kind"] == "pi0" else "pi0"
    folder = tmp_path / "mixed"
    folder.mkdir()
    (folder / "config.json").write_text((pi["policy"] / "config.json").read_text())
    theirs = pi["root"] / other
    if not theirs.exists():
        lerobot_tiny.make_pi(theirs, other, pi["tokenizer"], pi["stats"])
    (folder / "model.safetensors").write_bytes((theirs / "model.safetensors").read_bytes())
    with lerobot_tiny.tiny_pi(pi["vocab"]):
        code = export_main(["--lerobot", str(folder), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "model.safetensors" in err, err
    assert not (tmp_path / "out" / "contract.json").exists()


def test_a_folder_without_its_saved_processors_names_the_tokenizer_it_cannot_read_offline(pi, tmp_path):
    """Without policy_preprocessor.json the runner builds LeRobot's pi preprocessor, which names the hub's
    PaliGemma tokenizer: not in this machine's cache, so one line says so."""
    from qvla_compiler.core.errors import QvlaInputError

    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", "model.safetensors"):
        (bare / name).write_bytes((pi["policy"] / name).read_bytes())
    with pytest.raises(QvlaInputError, match="paligemma|tokenizer") as error:
        lr.LeRobotRunner(pi["out"], lerobot_dir=bare, dataset_stats=pi["stats"])
    assert "not readable offline" in str(error.value) and "\n" not in str(error.value)
