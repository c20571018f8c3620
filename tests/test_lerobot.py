"""A LeRobot policy folder and its dataset in, a compiled policy and its buffer out (issue 37).

No hub: a tiny SmolVLA initialised at random and saved with save_pretrained, its VLM a local folder,
and a tiny LeRobotDataset made with LeRobot's own create API (tests/lerobot_tiny.py). Export
(qvla-export --lerobot), calibrate (qvla-calib --lerobot-dataset), compile (qvla-compile in a
subprocess), run (runtime/lerobot_runner.py) and compare (qvla-eval --lerobot-dataset).

Needs the optional packages: pip install -e ".[lerobot]" && pip install --no-deps lerobot==0.4.4
"""

from __future__ import annotations

import json
from pathlib import Path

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

FRAMES = 8


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    vlm = lerobot_tiny.make_vlm(root / "vlm")
    policy = lerobot_tiny.make_policy(root / "policy", vlm)
    dataset = lerobot_tiny.make_dataset(root / "dataset")
    return {"root": root, "policy": policy, "dataset": dataset}


@pytest.fixture(scope="module")
def exported(tiny):
    out = tiny["root"] / "out"
    assert export_main(["--lerobot", str(tiny["policy"]), "-o", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def calibrated(tiny, exported):
    buffer = tiny["root"] / "buf" / "calib.npz"
    buffer.parent.mkdir()
    assert calib_main([str(exported), "--lerobot-dataset", str(tiny["dataset"]), "-o", str(buffer),
                       "--frames", str(FRAMES), "--seed", "3", "--no-progress"]) == 0
    return buffer


def _contract(out: Path) -> dict:
    return json.loads((out / "contract.json").read_text())


def test_export_writes_the_deployment_graphs_checked_against_pytorch_and_their_contract(exported, capsys):
    contract = _contract(exported)
    assert set(contract["graphs"]) == {"prefix", "denoise"}
    prefix, denoise = contract["graphs"]["prefix"], contract["graphs"]["denoise"]
    assert [i["name"] for i in prefix["inputs"]] == ["image_0", "image_masks", "lang_tokens", "lang_masks", "state"]
    assert prefix["inputs"][0]["shape"] == [1, 3, 64, 64] and prefix["batch"] == 1  # SmolVLM specializes the batch
    assert [i["name"] for i in denoise["inputs"]][:3] == ["x_t", "timestep", "prefix_pad_mask"]
    assert [i["name"] for i in denoise["inputs"]][3:] == [o["name"] for o in prefix["outputs"]][1:]
    assert denoise["batch"] == "dynamic" and denoise["outputs"][0]["name"] == "v_t"
    assert all(i["what"] and i["dtype"] in ("float32", "bool", "int64") for g in (prefix, denoise) for i in g["inputs"])
    assert prefix["max_rel_error"] < 1e-4 and denoise["max_rel_error"] < 1e-4
    assert contract["observation"]["images"] == [lerobot_tiny.IMAGE_KEY]
    assert contract["action"] == {"key": "action", "dim": 4, "chunk": 6, "padded_dim": 8, "n_action_steps": 6}
    assert contract["sampling"]["time"] == pytest.approx([1, 2 / 3, 1 / 3]) and contract["sampling"]["dt"] == pytest.approx(-1 / 3)
    import onnx

    for name in ("prefix", "denoise"):
        model = onnx.load(str(exported / f"{name}.onnx"))
        assert [i.name for i in model.graph.input] == [i["name"] for i in contract["graphs"][name]["inputs"]]
        assert [o.name for o in model.graph.output] == [o["name"] for o in contract["graphs"][name]["outputs"]]


def test_the_runner_gives_the_lerobot_policys_own_action_chunk(tiny, exported):
    """Same observation and noise: the runner's chunk (ORT graphs, the tokenizer padded to the graphs'
    fixed length) equals SmolVLAPolicy.predict_action_chunk after LeRobot's default preprocessing
    (padding to the longest) and postprocessing."""
    import torch
    from lerobot.policies.factory import make_pre_post_processors

    from qvla_compiler.models.lerobot import load_policy

    contract = _contract(exported)
    dataset = lr.open_dataset(tiny["dataset"], contract)
    observation = lr.frame_observation(dataset, 5, contract)
    observation["task"] = "push the blue block"  # shorter than tokenizer_max_length: padding masked
    runner = lr.LeRobotRunner(exported, dataset_stats=dataset.meta.stats)
    noise = runner.noise(seed=7)
    ours = runner({k: v for k, v in observation.items() if k != "episode_index"}, noise=noise)
    policy = load_policy(tiny["policy"])
    pre, post = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    batch = pre({k: v for k, v in observation.items() if k != "episode_index"})
    assert batch["observation.language.tokens"].shape[1] < contract["observation"]["lang_tokens"]
    with torch.no_grad():
        theirs = post(policy.predict_action_chunk(batch, noise=torch.from_numpy(noise)[None])).numpy()[0]
    assert ours.shape == (6, 4)
    np.testing.assert_allclose(ours, theirs, atol=1e-4 * max(1.0, float(np.abs(theirs).max())))
    # a uint8 HWC camera image is the same observation
    image = observation[lerobot_tiny.IMAGE_KEY].numpy()
    hwc = np.round(image.transpose(1, 2, 0) * 255).astype(np.uint8)
    assert np.allclose(hwc.astype(np.float32) / 255, image.transpose(1, 2, 0), atol=1e-6)  # PNG frames are 8-bit
    again = runner({**{k: v for k, v in observation.items() if k != "episode_index"}, lerobot_tiny.IMAGE_KEY: hwc},
                   noise=noise)
    np.testing.assert_allclose(again, ours, atol=1e-6)


def test_calibration_records_every_denoise_step_of_the_policys_loop_deterministically(tiny, exported, calibrated,
                                                                                     capsys):
    contract = _contract(exported)
    steps = contract["sampling"]["steps"]
    prefix = np.load(calibrated.with_name("calib.prefix.npz"))
    denoise = np.load(calibrated.with_name("calib.denoise.npz"))
    assert prefix["image_0"].shape == (FRAMES, 3, 64, 64) and prefix["lang_tokens"].dtype == np.int64
    assert denoise["x_t"].shape == (FRAMES * steps, 6, 8)
    np.testing.assert_allclose(denoise["timestep"], np.tile(contract["sampling"]["time"], FRAMES), rtol=1e-6)
    provenance = json.loads(calibrated.with_name("calib.json").read_text())
    frames = provenance["frames"]
    assert len(frames) == FRAMES and provenance["seed"] == 3
    assert provenance["samples"] == {"prefix": FRAMES, "denoise": FRAMES * steps}
    assert provenance["policy"]["weights_sha256"] == contract["policy"]["weights_sha256"]
    episodes = {f // lerobot_tiny.FRAMES for f in frames}
    assert episodes == set(range(lerobot_tiny.EPISODES))  # spread over every episode
    # the first step's x_t is the frame's noise; each later one is the float loop's own x_t
    first = denoise["x_t"][::steps]
    np.testing.assert_array_equal(first, np.stack([lr.frame_noise(contract, 3, f)[None][0] for f in frames]))
    assert not np.allclose(denoise["x_t"][1::steps], first)
    # the same seed: the same buffer, byte for byte in content
    again = calibrated.with_name("again.npz")
    assert calib_main([str(exported), "--lerobot-dataset", str(tiny["dataset"]), "-o", str(again),
                       "--frames", str(FRAMES), "--seed", "3", "--no-progress"]) == 0
    for graph, first_buffer in (("prefix", prefix), ("denoise", denoise)):
        other = np.load(again.with_name(f"again.{graph}.npz"))
        assert sorted(other.files) == sorted(first_buffer.files)
        for key in other.files:
            np.testing.assert_array_equal(other[key], first_buffer[key])
    out = capsys.readouterr().out
    assert f"{FRAMES * steps} samples for denoise" in out and f"{FRAMES} frames of 24 in 3 episodes, seed 3" in out


def test_compiled_w4a8_graphs_run_in_the_runner_and_stay_close_to_fp32(tiny, exported, calibrated, capsys):
    reports = {g: lerobot_tiny.compile_w4a8(exported / f"{g}.onnx", calibrated.with_name(f"calib.{g}.npz"), exported / f"{g}.w4a8.onnx")
               for g in ("prefix", "denoise")}
    for graph, report in reports.items():
        census = report["census"]
        assert census["selected"] > 0 and census["on_integer_kernel"] == census["selected"], (graph, census)
    assert {layer["region"] for layer in reports["denoise"]["layers"] if layer["quantized"]} == {"action"}
    assert {layer["region"] for layer in reports["prefix"]["layers"] if layer["quantized"]} == {"llm"}
    out = tiny["root"] / "eval.json"
    assert eval_main([str(exported), "--lerobot-dataset", str(tiny["dataset"]),
                      "--compiled", f"prefix={exported / 'prefix.w4a8.onnx'}",
                      "--compiled", f"denoise={exported / 'denoise.w4a8.onnx'}",
                      "--calib-json", str(calibrated.with_name("calib.json")), "--frames", "6", "--no-progress",
                      "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    calib_frames = json.loads(calibrated.with_name("calib.json").read_text())["frames"]
    assert len(result["frames"]) == 6 and not set(result["frames"]) & set(calib_frames)
    assert 0 < result["action_error"]["relative"] < 0.05
    assert result["vs_dataset"]["steps"] > 0
    printed = capsys.readouterr().out
    assert "6 held-out frames (8 calibration frames left out)" in printed and "compiled vs FP32" in printed


def test_the_export_folder_compiles_in_one_command_into_a_folder_the_runner_and_eval_read(tiny, exported, calibrated,
                                                                                          tmp_path, capsys):
    """qvla-compile EXPORT --calib calib.npz -o OUT: each graph with its calib.<graph>.npz, OUT a
    contract folder of its own (LeRobotRunner(OUT), qvla-eval EXPORT --compiled OUT)."""
    import subprocess
    import sys

    out = tmp_path / "w4a8"
    run = subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(exported), "--calib", str(calibrated),
                          "-o", str(out)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "qvla-compile: prefix:" in run.stdout and "qvla-compile: denoise:" in run.stdout
    contract = _contract(out)
    assert contract["compiled"]["bits"] == "w4a8" and set(contract["graphs"]) == {"prefix", "denoise"}
    for graph in ("prefix", "denoise"):
        report = json.loads((out / f"{graph}.report.json").read_text())
        assert report["census"]["on_integer_kernel"] == report["census"]["selected"] > 0
    dataset = lr.open_dataset(tiny["dataset"], contract)
    observation = {k: v for k, v in lr.frame_observation(dataset, 2, contract).items() if k != "episode_index"}
    runner = lr.LeRobotRunner(out, dataset_stats=dataset.meta.stats)
    assert runner.graph_files["denoise"] == out / "denoise.onnx"
    assert runner(observation, seed=1).shape == (6, 4)
    capsys.readouterr()
    assert eval_main([str(exported), "--lerobot-dataset", str(tiny["dataset"]), "--compiled", str(out),
                      "--frames", "4", "--no-progress"]) == 0
    assert "prefix=prefix.onnx, denoise=denoise.onnx" in capsys.readouterr().out
    # a buffer missing: exit 2 before any work, nothing written; -o the export folder itself: refused
    missing = subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(exported), "--calib",
                              str(tmp_path / "none.npz"), "-o", str(tmp_path / "never")], capture_output=True, text=True)
    assert missing.returncode == 2 and "calibration buffer" in missing.stderr and len(missing.stderr.splitlines()) == 1
    assert not (tmp_path / "never").exists()
    itself = subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(exported), "--calib", str(calibrated),
                             "-o", str(exported)], capture_output=True, text=True)
    assert itself.returncode == 2 and "the export folder itself" in itself.stderr
    # the second graph's buffer is not a buffer: the first graph, compiled already, is removed with the folder
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "c.prefix.npz").write_bytes(calibrated.with_name("calib.prefix.npz").read_bytes())
    (bad / "c.denoise.npz").write_bytes(b"not an npz")
    failed = subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(exported), "--calib", str(bad / "c.npz"),
                             "-o", str(tmp_path / "half")], capture_output=True, text=True, timeout=600)
    assert failed.returncode == 2 and "c.denoise.npz" in failed.stderr, failed.stderr
    assert not (tmp_path / "half").exists()


@pytest.mark.slow
def test_unrolled_chunk_graph_export_calibration_compile_and_eval(tiny, tmp_path):
    out = tmp_path / "out"
    assert export_main(["--lerobot", str(tiny["policy"]), "-o", str(out), "--unroll", "3"]) == 0
    chunk = _contract(out)["graphs"]["chunk"]
    assert chunk["unrolled_steps"] == 3 and chunk["max_rel_error"] < 1e-4
    assert [i["name"] for i in chunk["inputs"]][-1] == "noise"
    buffer = tmp_path / "calib.npz"
    assert calib_main([str(out), "--lerobot-dataset", str(tiny["dataset"]), "-o", str(buffer), "--frames", "6",
                       "--no-progress"]) == 0
    assert np.load(tmp_path / "calib.chunk.npz")["noise"].shape == (6, 6, 8)
    # the float chunk graph gives the float prefix + denoise loop's actions
    contract = _contract(out)
    dataset = lr.open_dataset(tiny["dataset"], contract)
    steps = lr.LeRobotRunner(out, dataset_stats=dataset.meta.stats)
    whole = lr.LeRobotRunner(out, {"chunk": out / "chunk.onnx"}, dataset_stats=dataset.meta.stats)
    observation = {k: v for k, v in lr.frame_observation(dataset, 3, contract).items() if k != "episode_index"}
    np.testing.assert_allclose(whole(observation, seed=1), steps(observation, seed=1), atol=1e-5)
    report = lerobot_tiny.compile_w4a8(out / "chunk.onnx", tmp_path / "calib.chunk.npz", out / "chunk.w4a8.onnx")
    assert report["census"]["on_integer_kernel"] == report["census"]["selected"] > 0
    assert eval_main([str(out), "--lerobot-dataset", str(tiny["dataset"]), "--compiled",
                      f"chunk={out / 'chunk.w4a8.onnx'}", "--frames", "4", "--no-progress"]) == 0


# --- bad input: exit 2, one line naming what is missing ---

def _one_line_error(capsys, code: int) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    return err


def test_a_bad_policy_folder_exits_2_naming_what_is_missing(tiny, tmp_path, capsys):
    out = str(tmp_path / "out")
    assert "no such folder" in _one_line_error(capsys, export_main(["--lerobot", str(tmp_path / "nope"), "-o", out]))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no config.json" in _one_line_error(capsys, export_main(["--lerobot", str(empty), "-o", out]))
    groot = tmp_path / "groot"
    groot.mkdir()
    (groot / "config.json").write_text(json.dumps({"type": "groot"}))
    err = _one_line_error(capsys, export_main(["--lerobot", str(groot), "-o", out]))
    assert "policy type 'groot' is not supported" in err and "nvidia/GR00T-N1.5-3B" in err
    (groot / "config.json").write_text(json.dumps({"type": "act"}))
    assert "supported: smolvla, pi0, pi05" in _one_line_error(capsys, export_main(["--lerobot", str(groot), "-o", out]))
    weightless = tmp_path / "weightless"
    weightless.mkdir()
    (weightless / "config.json").write_text((tiny["policy"] / "config.json").read_text())
    assert "no model.safetensors" in _one_line_error(capsys, export_main(["--lerobot", str(weightless), "-o", out]))
    assert "--unroll needs --lerobot" in _one_line_error(capsys, export_main(["-o", out, "--unroll", "2"]))


def test_a_bad_dataset_or_frame_choice_exits_2_naming_what_is_missing(tiny, exported, tmp_path, capsys):
    def calib(*extra, dataset=tiny["dataset"]):
        return calib_main([str(exported), "--lerobot-dataset", str(dataset), "-o", str(tmp_path / "b.npz"),
                           "--no-progress", *extra])

    assert "not a LeRobotDataset folder" in _one_line_error(capsys, calib(dataset=tmp_path))
    assert "--frames 1000: the dataset has only 24 frames" in _one_line_error(capsys, calib("--frames", "1000"))
    assert "the dataset has no episode 7" in _one_line_error(capsys, calib("--episodes", "0,7"))
    assert "no contract.json" in _one_line_error(capsys, calib_main([str(tiny["policy"]), "--lerobot-dataset",
                                                                     str(tiny["dataset"]), "-o", str(tmp_path / "b.npz")]))
    # a dataset without the policy's camera
    other = tmp_path / "other"
    features = {"observation.images.wrist": {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
                "action": {"dtype": "float32", "shape": (4,), "names": None}}
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create("local/other", fps=10, features=features, root=other, use_videos=False)
    for _ in range(2):
        dataset.add_frame({"observation.images.wrist": np.zeros((8, 8, 3), np.uint8),
                           "observation.state": np.zeros(8, np.float32), "action": np.zeros(4, np.float32),
                           "task": "stop"})
    dataset.save_episode()
    dataset.finalize()
    capsys.readouterr()
    err = _one_line_error(capsys, calib(dataset=other))
    assert f"has no '{lerobot_tiny.IMAGE_KEY}'" in err and "observation.images.wrist" in err
    assert "needs --compiled" in _one_line_error(capsys, eval_main([str(exported), "--lerobot-dataset",
                                                                    str(tiny["dataset"])]))


def test_a_video_dataset_decodes_to_the_image_datasets_frames_and_calibrates(tiny, exported, tmp_path, capsys):
    """The same episodes stored as AV1 videos (LeRobot's default): its frames, decoded through PyAV
    (the torchvision stand-in of runtime/lerobot_env.py when torchcodec is absent), are the PNG
    dataset's up to the codec's loss, and qvla-calib reads it."""
    videos = lerobot_tiny.make_dataset(tmp_path / "videos", videos=True)
    assert list(videos.glob("videos/**/*.mp4"))
    contract = _contract(exported)
    png, av1 = lr.open_dataset(tiny["dataset"], contract), lr.open_dataset(videos, contract)
    for index in (0, 5, 13, 23):
        a, b = png[index][lerobot_tiny.IMAGE_KEY], av1[index][lerobot_tiny.IMAGE_KEY]
        assert a.shape == b.shape and float((a - b).abs().mean()) < 0.03, index
    capsys.readouterr()
    assert calib_main([str(exported), "--lerobot-dataset", str(videos), "-o", str(tmp_path / "v.npz"),
                       "--frames", "4", "--no-progress"]) == 0
    assert np.load(tmp_path / "v.prefix.npz")["image_0"].shape[0] == 4


def test_frames_are_spread_over_the_episodes_seeded_and_never_the_excluded_ones():
    ranges = [(0, 0, 10), (1, 10, 13), (2, 13, 40)]
    frames = lr.select_frames(ranges, 9, seed=0)
    assert frames == lr.select_frames(ranges, 9, seed=0) != lr.select_frames(ranges, 9, seed=1)
    assert [sum(a <= f < b for f in frames) for _, a, b in ranges] == [3, 3, 3]
    assert len(set(frames)) == 9
    held_out = lr.select_frames(ranges, 20, seed=0, exclude=frames)
    assert len(held_out) == 20 and not set(held_out) & set(frames)
    assert len(lr.select_frames([(0, 0, 2), (1, 2, 30)], 10, seed=0)) == 10  # a short episode's share moves on
    assert lr.select_frames(ranges, 2, seed=0)[0] < 10 <= 13 <= lr.select_frames(ranges, 2, seed=0)[1]
