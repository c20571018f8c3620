"""A LeRobot policy folder to the ONNX graphs a deployment runs, and their I/O contract.

``qvla-export --lerobot DIR -o OUT [--unroll N]``: DIR is what ``policy.save_pretrained(DIR)``
writes (``config.json`` + ``model.safetensors``), read offline; the policy type comes from its
config. Supported: SmolVLA, pi0, pi0.5. (GR00T N1.5: LeRobot builds it from the hub's
nvidia/GR00T-N1.5-3B, so a saved folder cannot be read offline; bench/real_graphs exports its graphs
from config objects.)

Writes into OUT:

- ``prefix.onnx``: the observation through the VLM, once per chunk (its K/V cache out);
- ``denoise.onnx``: one denoise step of the action expert, the prefix K/V as inputs;
- ``chunk.onnx`` with ``--unroll N``: the whole sampling loop, N steps unrolled;
- ``contract.json``: every graph's inputs and outputs (name, shape, dtype, what each is), the
  sampling loop, the observation keys the policy reads, the policy folder and its hashes.

Each graph is checked against PyTorch on random inputs in ONNX Runtime; the max relative error
(max |onnx - torch| / max |torch| over the graph's float outputs) is printed and recorded.
The graphs are listed in models/lerobot_graphs.py (SmolVLA) and models/lerobot_pi_graphs.py (pi0, pi0.5); the contract is read by runtime/lerobot_contract.py,
the runner is runtime/lerobot_runner.py.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
from importlib.metadata import version
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from qvla_compiler.core import io_contract
from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.hashing import file_sha256
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.runtime.lerobot_contract import CONTRACT, CONTRACT_FORMAT, load_config, read_policy_type
from qvla_compiler.runtime.lerobot_env import LEROBOT_VERSION, smolvla_processor_as_tokenizer

from .dynamo_export import export_batch_or_one
from .lerobot_graphs import SmolVLAGraphs
from .lerobot_pi_graphs import PiGraphs
from .openpi_gemma import install_openpi_gemma

CHECK_RTOL = 1e-3


def load_policy(folder: str | os.PathLike, config=None):
    """The LeRobot policy in ``folder`` with its weights, float32, eval, on the CPU."""
    config = config or load_config(folder)
    if config.type == "smolvla":
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # optional: the lerobot extra

        try:  # LeRobot prints what it loads ("Reducing the number of VLM layers", ...): not this command's output
            with smolvla_processor_as_tokenizer(), contextlib.redirect_stdout(io.StringIO()):
                policy = SmolVLAPolicy.from_pretrained(str(folder), config=config)
        except OSError as exc:  # the VLM's config or tokenizer is neither a folder nor in the hub cache
            raise QvlaInputError(f"--lerobot {folder}: SmolVLA's VLM {config.vlm_model_name!r} is not readable offline "
                                 f"(a local folder, or a hub id in the Hugging Face cache): "
                                 f"{' '.join(str(exc).split())[:200]}") from None
    elif config.type in ("pi0", "pi05"):
        policy = _load_pi(Path(folder), config)
    else:  # read_policy_type let only SUPPORTED through
        raise AssertionError(config.type)
    return policy.float().eval()


def _load_pi(folder: Path, config):
    """PI0Policy / PI05Policy with the folder's weights, every key loaded. (LeRobot's own
    from_pretrained prints and returns a randomly initialised model when a key does not fit.)"""
    from safetensors.torch import load_file  # optional: the lerobot extra

    if config.type == "pi0":
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy as Policy  # optional: the lerobot extra
    else:
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy as Policy  # optional: the lerobot extra
    install_openpi_gemma()
    config.dtype = "float32"
    with contextlib.redirect_stdout(io.StringIO()), _logs_below_error_dropped():  # transformers' and LeRobot's notes
        policy = Policy(config)
        state = policy._fix_pytorch_state_dict_keys(load_file(str(folder / "model.safetensors")), config)  # noqa: SLF001
    state = {key if key.startswith("model.") else f"model.{key}": value for key, value in state.items()}
    own = policy.state_dict()
    wrong = [k for k, v in state.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if wrong:
        raise QvlaInputError(f"--lerobot {folder}/model.safetensors: {wrong[0]} is {tuple(state[wrong[0]].shape)}, "
                             f"the config's {config.type} has {tuple(own[wrong[0]].shape)}")
    missing, unexpected = policy.load_state_dict(state, strict=False)
    tied = _tied_to_loaded(policy, state)
    missing = [k for k in missing if k not in tied]
    if missing or unexpected:
        what = f"has no {missing[0]}" if missing else f"has {unexpected[0]}, which the config's model has not"
        raise QvlaInputError(f"--lerobot {folder}/model.safetensors {what} ({len(missing)} missing, "
                             f"{len(unexpected)} unexpected keys)")
    return policy


@contextlib.contextmanager
def _logs_below_error_dropped():
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


def _tied_to_loaded(policy, loaded: dict) -> set[str]:
    """The parameters that share storage with one in ``loaded`` (save_pretrained stores a tied tensor once)."""
    tensors = dict(policy.named_parameters(remove_duplicate=False))
    stored = {t.data_ptr() for name, t in tensors.items() if name in loaded}
    return {name for name, t in tensors.items() if name not in loaded and t.data_ptr() in stored}


def graphs_of(policy):
    if policy.config.type == "smolvla":
        return SmolVLAGraphs(policy.model)
    return PiGraphs(policy.model, policy.config.type)


# --- the check against PyTorch ---

def _torch_outputs(module, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
    with torch.no_grad():
        out = module(*[torch.from_numpy(v) for v in inputs.values()])
    out = out if isinstance(out, (tuple, list)) else (out,)
    return [o.detach().numpy() for o in out]


def _ort_outputs(path: Path, inputs: dict[str, np.ndarray], threads: int = 2) -> list[np.ndarray]:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return session.run(None, {i.name: inputs[i.name] for i in session.get_inputs()})


def max_rel_error(reference: list[np.ndarray], got: list[np.ndarray]) -> float:
    """max |got - ref| / max |ref| over the float outputs; a boolean or integer output must match exactly."""
    worst = 0.0
    for ref, out in zip(reference, got):
        if ref.shape != out.shape:
            return float("inf")
        if ref.dtype.kind in "biu":
            if not np.array_equal(ref, out):
                return float("inf")
            continue
        worst = max(worst, float(np.max(np.abs(out - ref)) / (np.max(np.abs(ref)) + 1e-12)))
    return worst


def check_graph(module, path: Path, inputs: dict[str, np.ndarray], name: str) -> float:
    err = max_rel_error(_torch_outputs(module, inputs), _ort_outputs(path, inputs))
    if not err <= CHECK_RTOL:
        raise RuntimeError(f"{path}: the {name} graph in ONNX Runtime differs from PyTorch (max rel error {err:.2e})")
    return err


# --- export ---

def export_lerobot(folder: str | os.PathLike, out: str | os.PathLike, unroll: int | None = None, seed: int = 0,
                   log=print) -> dict:
    """Export ``folder``'s graphs into ``out``, check each against PyTorch, write the contract; returns it."""
    folder, out = Path(folder).resolve(), Path(out)
    kind = read_policy_type(folder)
    config = load_config(folder)
    if unroll is not None and unroll < 1:
        raise QvlaInputError(f"--unroll must be >= 1, got {unroll}")
    if not config.image_features:
        raise QvlaInputError(f"--lerobot {folder}: the config has no image input feature")
    policy = load_policy(folder, config)
    g = graphs_of(policy)
    out.mkdir(parents=True, exist_ok=True)
    graphs: dict[str, dict] = {}

    # prefix: random observation inputs
    prefix = g.prefix_module()
    example = g.random_prefix_inputs(2, seed)
    prefix_len = int(_torch_outputs(prefix, example)[0].shape[1])
    prefix_out = [s["name"] for s in g.prefix_outputs_spec(prefix_len)]
    info = export_batch_or_one(prefix, lambda b: g.random_prefix_inputs(b, seed), out / "prefix.onnx", prefix_out,
                               try_dynamic="prefix" not in g.fixed_batch)
    check = g.random_prefix_inputs(1 if not info["dynamic_batch"] else 2, seed + 1)
    graphs["prefix"] = {"file": "prefix.onnx", "inputs": g.prefix_inputs_spec(),
                        "outputs": g.prefix_outputs_spec(prefix_len), **_batch_info(info),
                        "max_rel_error": check_graph(prefix, out / "prefix.onnx", check, "prefix"),
                        "runs": "once per chunk"}

    # denoise: the prefix's own K/V of random observations, a random x_t and t
    denoise = g.denoise_module()

    def denoise_inputs(batch: int, s: int) -> dict[str, np.ndarray]:
        kv = _torch_outputs(prefix, g.random_prefix_inputs(batch, s))
        rng = np.random.default_rng(s)
        inputs = {**g.random_step_inputs(batch, s), "x_t": g.random_noise(batch, s),
                  "timestep": rng.uniform(0.05, 1.0, batch).astype(np.float32)}
        inputs.update(zip(prefix_out, kv))
        return inputs

    info = export_batch_or_one(denoise, lambda b: denoise_inputs(b, seed), out / "denoise.onnx", ["v_t"],
                               try_dynamic="denoise" not in g.fixed_batch)
    check = denoise_inputs(1 if not info["dynamic_batch"] else 2, seed + 1)
    graphs["denoise"] = {"file": "denoise.onnx", "inputs": g.denoise_inputs_spec(prefix_len),
                         "outputs": [g.action_spec("v_t")], **_batch_info(info),
                         "max_rel_error": check_graph(denoise, out / "denoise.onnx", check, "denoise"),
                         "runs": f"{g.steps} times per chunk (the sampling loop)"}

    if unroll:
        steps = getattr(config, g.steps_field)
        setattr(config, g.steps_field, unroll)  # sample_actions reads it: the N steps the graph unrolls
        try:
            chunk = g.chunk_module()

            def chunk_inputs(batch: int, s: int) -> dict[str, np.ndarray]:
                return {**g.random_prefix_inputs(batch, s), **g.random_step_inputs(batch, s),
                        "noise": g.random_noise(batch, s)}

            info = export_batch_or_one(chunk, lambda b: chunk_inputs(b, seed), out / "chunk.onnx", ["actions"],
                                       try_dynamic="chunk" not in g.fixed_batch)
            check = chunk_inputs(1 if not info["dynamic_batch"] else 2, seed + 1)
            graphs["chunk"] = {"file": "chunk.onnx", "inputs": g.chunk_inputs_spec(),
                               "outputs": [g.action_spec("actions")], **_batch_info(info), "unrolled_steps": unroll,
                               "max_rel_error": check_graph(chunk, out / "chunk.onnx", check, "chunk"),
                               "runs": "once per chunk (instead of prefix + denoise)"}
        finally:
            setattr(config, g.steps_field, steps)
    graphs = {name: _fix_batch(entry) for name, entry in graphs.items()}
    contract = build_contract(folder, kind, config, g, graphs, prefix_len)
    write_json_atomic(out / CONTRACT, contract)
    for name, entry in graphs.items():
        batch = "dynamic batch" if entry["batch"] == "dynamic" else f"batch {entry['batch']}"
        log(f"wrote {out / entry['file']} ({name}: {len(entry['inputs'])} inputs, {batch}); "
            f"ONNX Runtime matches PyTorch (max rel error {entry['max_rel_error']:.1e})")
    log(f"wrote {out / CONTRACT} ({kind}: {g.cameras} camera(s), chunk {config.chunk_size}, {g.steps} denoise steps, "
        f"prefix {prefix_len} tokens)")
    return contract


def _batch_info(info: dict) -> dict:
    return {"batch": "dynamic" if info["dynamic_batch"] else 1, "external_data": info["external_data"]}


def _fix_batch(entry: dict) -> dict:
    """A graph exported at batch 1: axis 0 of its inputs and outputs is 1, not "batch"."""
    if entry["batch"] != "dynamic":
        for spec in entry["inputs"] + entry["outputs"]:
            spec["shape"] = [entry["batch"] if d == "batch" else d for d in spec["shape"]]
    return entry


def build_contract(folder: Path, kind: str, config, g, graphs: dict, prefix_len: int) -> dict:
    steps = g.steps
    image_keys = list(config.image_features)
    empty = [k for k in image_keys if k.rsplit(".", 1)[-1].startswith("empty_camera_")]
    return {
        "format": CONTRACT_FORMAT,
        "policy": {"type": kind, "folder": str(folder), "config_sha256": file_sha256(folder / "config.json"),
                   "weights_sha256": file_sha256(folder / "model.safetensors"), "lerobot": version("lerobot"),
                   "lerobot_tested": LEROBOT_VERSION},
        "observation": {
            "images": [k for k in image_keys if k not in empty], "empty_cameras": empty,
            "state": "observation.state" if config.robot_state_feature else None, "state_enters": g.state_enters,
            "task": "the instruction string (the policy's tokenizer pads it to tokenizer_max_length)",
            "image_hw": list(g.image_hw), "lang_tokens": g.lang_len,
        },
        "action": {"key": "action", "dim": int(config.action_feature.shape[0]), "chunk": int(config.chunk_size),
                   "padded_dim": int(config.max_action_dim), "n_action_steps": int(config.n_action_steps)},
        "sampling": {"steps": steps, "time": [1.0 - s / steps for s in range(steps)], "dt": -1.0 / steps,
                     "update": "x = x + dt * v_t, from x = noise at t = 1",
                     "noise": "standard normal, (batch, chunk, padded_dim)"},
        "prefix_tokens": prefix_len,
        "graphs": graphs,
    }


def run_export(args) -> int:
    """qvla-export --lerobot DIR -o OUT [--unroll N] (models/export.py's command line)."""
    read_policy_type(args.lerobot)
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise QvlaInputError(f"-o {out}: with --lerobot, -o is a folder (it gets prefix.onnx, denoise.onnx, {CONTRACT})")
    if out.resolve() == Path(args.lerobot).resolve():
        raise QvlaInputError(f"-o {out}: the policy folder itself; write the graphs elsewhere")
    folder = Path(args.lerobot)
    io_contract.check_output_paths({}, io_contract.protected_inputs(
        others=[("the policy's config", folder / "config.json"), ("the policy's weights", folder / "model.safetensors")]),
        folders={"-o": (out, ["prefix.onnx", "denoise.onnx", "chunk.onnx", CONTRACT])})
    export_lerobot(args.lerobot, out, unroll=args.unroll)
    return 0
