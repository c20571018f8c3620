"""An exported ONNX VLA policy in ONNX Runtime (or OpenVINO), and the closed loop that runs it in an env.

Loop (one episode): every EXECUTE env steps the policy is called once on the current observation,
the instruction and a fresh noise tensor, and returns a chunk of H actions; the first EXECUTE
(at most H) are executed. The noise of chunk j of an episode with seed s is drawn from
``numpy.random.default_rng([s, stream, j])``, so every model evaluated on that episode gets
exactly the same noise for its j-th chunk, and a reference model run on the same feeds sees the
same observations *and* the same noise as the model under test.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.probes import session_options
from qvla_compiler.runtime.contract import ACTION_DIM, CHUNK, OUTPUT, REQUIRED_INPUTS, policy_inputs
from qvla_compiler.runtime.tokenizer import from_metadata


def chunk_noise(episode_seed: int, chunk: int, horizon: int, stream: int = 0) -> np.ndarray:
    """float32 (1, H, 4) standard normal noise for chunk ``chunk`` of an episode."""
    rng = np.random.default_rng([int(episode_seed), int(stream), int(chunk)])
    return rng.standard_normal((1, horizon, ACTION_DIM)).astype(np.float32)


def _fed_inputs() -> dict[str, tuple[str, tuple[int | None, ...]]]:
    """What the runtime feeds each policy input: its ORT type and the sizes of axes 1.. (None: the
    policy's own, read from the model); axis 0 is the batch, 1 (runtime/contract.py)."""
    # the observations the feeds come from; optional: runtime.envs imports gymnasium and mujoco (the sim extra)
    from qvla_compiler.runtime.envs import IMAGE_SIZE, STATE_DIM

    image = ("tensor(float)", (3, IMAGE_SIZE, IMAGE_SIZE))
    return {"image": image, "wrist": image, "tokens": ("tensor(int64)", (None,)),
            "state": ("tensor(float)", (STATE_DIM,)), "noise": ("tensor(float)", (None, ACTION_DIM))}


def check_input_signature(path: str | os.PathLike, inputs: dict) -> None:
    """Refuse, in one line, a policy whose declared input dtypes or static sizes cannot take the
    runtime's feeds (ORT would fail at the first step, with a traceback)."""
    for name, (dtype, sizes) in _fed_inputs().items():
        arg = inputs.get(name)
        if arg is None:
            continue
        shape = None if arg.shape is None else list(arg.shape)
        fed = [1, *sizes]
        wanted = f"{dtype[7:-1]} [1, {', '.join('*' if d is None else str(d) for d in sizes)}]"
        declared = f"{arg.type} {shape}"
        if arg.type != dtype:
            raise QvlaInputError(f"{path}: policy input {name!r} is declared {declared}; the runtime feeds {wanted}")
        if shape is not None and len(shape) != len(fed):
            raise QvlaInputError(f"{path}: policy input {name!r} has rank {len(shape)} ({declared}); the runtime "
                                 f"feeds {wanted}")
        for axis, (dim, size) in enumerate(zip(shape or (), fed)):
            if isinstance(dim, int) and dim > 0 and size is not None and dim != size:
                raise QvlaInputError(f"{path}: policy input {name!r} has size {dim} on axis {axis} ({declared}); "
                                     f"the runtime feeds {wanted}")


RUNTIMES = ("onnxruntime", "openvino")
HANDOFF_INSTALL = "pip install -e .[handoff]"
OV_PRECISIONS = ("f32", "bf16", "f16", "auto")  # "auto": the CPU plugin's own default (bf16 on AMX/AVX512-BF16 CPUs)

# OpenVINO element types in ONNX Runtime's spelling (NodeArg.type), so check_input_signature reads both.
_OV_TO_ORT_TYPE = {"f32": "float", "f64": "double", "f16": "float16", "bf16": "bfloat16", "i64": "int64",
                   "i32": "int32", "i16": "int16", "i8": "int8", "u64": "uint64", "u32": "uint32", "u16": "uint16",
                   "u8": "uint8", "boolean": "bool", "string": "string"}


@dataclass(frozen=True)
class InputSpec:
    """A declared model input in ONNX Runtime's spelling: ``type`` "tensor(float)", ``shape`` a list of
    int (static) or None (dynamic), like ``onnxruntime.NodeArg``."""

    name: str
    type: str
    shape: list


def import_openvino():
    """The openvino module, or a one-line input error naming the optional extra that installs it."""
    try:
        import openvino  # optional: the handoff extra (--runtime openvino)
    except ImportError as exc:
        raise QvlaInputError(f"--runtime openvino needs the OpenVINO package, which is not installed: "
                             f"{HANDOFF_INSTALL}") from exc
    return openvino


def _load_error(path: Path, runtime: str, exc: Exception) -> QvlaInputError:
    text = str(exc).strip()
    msg = text.splitlines()[0] if text else type(exc).__name__
    return QvlaInputError(f"{path} could not be loaded by {runtime}: {msg}")


def onnx_metadata(path: Path) -> dict[str, str]:
    """The model's metadata_props (what ONNX Runtime's custom_metadata_map holds), read without
    its external data."""
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


class _OrtSession:
    """ONNX Runtime's CPU provider."""

    name = "onnxruntime"

    def __init__(self, path: Path, threads: int | None):
        options = session_options()
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        self.threads = threads
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT raises its own exception types for unreadable models
            raise _load_error(path, "ONNX Runtime", exc) from exc
        self.inputs = {i.name: i for i in self.session.get_inputs()}
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)

    def run(self, output: str, feeds: dict[str, np.ndarray]) -> np.ndarray:
        return self.session.run([output], feeds)[0]

    def info(self) -> dict:
        return {"name": self.name, "version": ort.__version__, "providers": self.session.get_providers(),
                "intra_op_num_threads": self.threads}


class OpenVinoSession:
    """OpenVINO's CPU plugin, compiled for latency: one stream, ``threads`` inference threads, no
    core pinning (other processes share the cores), INFERENCE_PRECISION_HINT ``precision``."""

    name = "openvino"

    def __init__(self, path: Path, threads: int | None, precision: str = "f32"):
        ov = import_openvino()
        if precision not in OV_PRECISIONS:
            raise QvlaInputError(f"OpenVINO inference precision must be one of {', '.join(OV_PRECISIONS)}, got {precision!r}")
        self.config = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1, "ENABLE_CPU_PINNING": False}
        if threads:
            self.config["INFERENCE_NUM_THREADS"] = int(threads)
        if precision != "auto":
            self.config["INFERENCE_PRECISION_HINT"] = precision
        self.precision = precision
        self.core = ov.Core()
        try:
            model = self.core.read_model(str(path))
            self.session = self.core.compile_model(model, "CPU", self.config)
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses of its own
            raise _load_error(path, "OpenVINO", exc) from exc
        self.version = ov.get_version()
        self.inputs = {}
        for port in self.session.inputs:
            name = port.get_any_name()
            dims = [d.get_length() if d.is_static else None for d in port.get_partial_shape()]
            kind = port.get_element_type().get_type_name()
            self.inputs[name] = InputSpec(name, f"tensor({_OV_TO_ORT_TYPE.get(kind, kind)})", dims)
        self.outputs = [o.get_any_name() for o in self.session.outputs]
        self.request = self.session.create_infer_request()
        self.metadata = onnx_metadata(path)

    def run(self, output: str, feeds: dict[str, np.ndarray]) -> np.ndarray:
        return self.request.infer(feeds, share_outputs=False)[self.session.output(output)]

    def info(self) -> dict:
        prop = self.session.get_property
        return {"name": self.name, "version": self.version, "device": "CPU",
                "device_name": self.core.get_property("CPU", "FULL_DEVICE_NAME"),
                "inference_precision_hint": str(prop("INFERENCE_PRECISION_HINT").get_type_name()),
                "execution_mode_hint": str(prop("EXECUTION_MODE_HINT")).split(".")[-1],
                "performance_hint": str(prop("PERFORMANCE_HINT")).split(".")[-1],
                "inference_num_threads": int(prop("INFERENCE_NUM_THREADS")),
                "num_streams": int(prop("NUM_STREAMS")),
                "requested": {k: str(v) for k, v in self.config.items()}}


class OnnxPolicy:
    """An ONNX policy with the qvla I/O contract (runtime/contract.py), run by ONNX Runtime's CPU
    provider or (``runtime="openvino"``, the optional extra ``.[handoff]``) OpenVINO's CPU plugin."""

    def __init__(self, path: str | os.PathLike, threads: int | None = None, runtime: str = "onnxruntime",
                 ov_precision: str = "f32"):
        path = Path(path)
        if runtime not in RUNTIMES:
            raise QvlaInputError(f"unknown runtime {runtime!r} (one of {', '.join(RUNTIMES)})")
        if runtime == "openvino":
            import_openvino()  # before the model: a missing install is the error to report
        if not path.is_file():
            raise QvlaInputError(f"model file not found: {path}")
        self.backend = _OrtSession(path, threads) if runtime == "onnxruntime" else OpenVinoSession(path, threads, ov_precision)
        self.runtime = runtime
        self.session = self.backend.session  # ort.InferenceSession or openvino.CompiledModel
        self.path = path
        self.inputs = self.backend.inputs
        missing = [n for n in REQUIRED_INPUTS if n not in self.inputs]
        if missing:
            raise QvlaInputError(f"{path} lacks policy input(s) {', '.join(missing)} (has {', '.join(self.inputs)})")
        outputs = self.backend.outputs
        if OUTPUT not in outputs:
            raise QvlaInputError(f"{path} has no {OUTPUT!r} output (has {', '.join(outputs)})")
        check_input_signature(path, self.inputs)  # dtypes and shapes too, not only names
        self.horizon = self._static_dim("noise", 1)
        tokens = self.inputs["tokens"].shape[1]
        self.max_tokens = tokens if isinstance(tokens, int) else None
        self.use_wrist = "wrist" in self.inputs
        self.tokenizer = from_metadata(self.backend.metadata)  # the model's own vocabulary, if it has one

    def runtime_info(self) -> dict:
        """Which runtime runs the policy and how (for OpenVINO its INFERENCE_PRECISION_HINT)."""
        return self.backend.info()

    def _static_dim(self, name: str, axis: int) -> int:
        dim = self.inputs[name].shape[axis]
        if isinstance(dim, int) and dim > 0:
            return dim
        return CHUNK

    def feeds(self, obs: dict, instruction: str, noise: np.ndarray) -> dict[str, np.ndarray]:
        """Every model input (batch 1) for one observation, its instruction and the chunk's noise."""
        kwargs = {"use_wrist": self.use_wrist, "tokenizer": self.tokenizer}
        if self.max_tokens is not None:
            kwargs["max_tokens"] = self.max_tokens
        feeds = policy_inputs(obs, instruction, **kwargs)
        feeds["noise"] = np.asarray(noise, dtype=np.float32).reshape(1, self.horizon, ACTION_DIM)
        return {k: v for k, v in feeds.items() if k in self.inputs}

    def run(self, feeds: dict[str, np.ndarray]) -> np.ndarray:
        """Actions (B, H, 4) for a feed dict (extra keys are ignored)."""
        return self.backend.run(OUTPUT, {k: feeds[k] for k in self.inputs})

    def act_chunk(self, obs: dict, instruction: str, noise: np.ndarray) -> np.ndarray:
        """The (H, 4) action chunk for one observation."""
        return self.run(self.feeds(obs, instruction, noise))[0]


@dataclass
class EpisodeResult:
    success: bool
    steps: int
    chunks: int
    latencies: list[float] = field(default_factory=list)  # seconds per chunk of the policy
    reference_latencies: list[float] = field(default_factory=list)
    abs_errors: list[np.ndarray] = field(default_factory=list)  # |a - a_ref| of executed actions
    chunk_abs_errors: list[np.ndarray] = field(default_factory=list)  # over the whole chunk
    seconds: float = 0.0  # the episode's wall time: reset, rendering, physics, policy and reference


def run_episode(env, seed: int, policy: OnnxPolicy, execute: int, reference: OnnxPolicy | None = None,
                record=None, stream: int = 0, task: int | None = None) -> EpisodeResult:
    """One closed-loop episode of ``policy`` in ``env`` (reset with ``seed``).

    ``reference`` is run on the very feeds the policy saw (same observation, same noise); its
    actions are only compared, never executed. ``record(feeds)`` is called for every chunk.
    ``task`` selects the env's task for this episode (reset option), else the env's own choice.
    """
    began = time.perf_counter()
    obs, info = env.reset(seed=int(seed), options=None if task is None else {"task": int(task)})
    instruction = info["instruction"]
    execute = max(1, min(int(execute), policy.horizon))
    result = EpisodeResult(success=False, steps=0, chunks=0)
    frames = hasattr(env.unwrapped, "render_images")
    done = False
    while not done:
        feeds = policy.feeds(obs, instruction, chunk_noise(seed, result.chunks, policy.horizon, stream))
        if record is not None:
            record(feeds)
        start = time.perf_counter()
        actions = policy.run(feeds)[0]
        result.latencies.append(time.perf_counter() - start)
        if reference is not None:
            start = time.perf_counter()
            same_inputs = set(reference.inputs) <= set(feeds)
            ref = reference.run(feeds if same_inputs else reference.feeds(obs, instruction, feeds["noise"]))[0]
            result.reference_latencies.append(time.perf_counter() - start)
            diff = np.abs(actions.astype(np.float64) - ref.astype(np.float64))
            result.chunk_abs_errors.append(diff)
        result.chunks += 1
        for k in range(execute):
            if frames:  # only the chunk's last step is observed (the next chunk's feeds): skip the others' renders
                env.unwrapped.render_images = k == execute - 1
            obs, _, terminated, truncated, info = env.step(actions[k])
            result.steps += 1
            if reference is not None:
                result.abs_errors.append(diff[k])
            if terminated or truncated:
                done = True
                break
    if frames:
        env.unwrapped.render_images = True
    result.success = bool(info["is_success"])
    result.seconds = time.perf_counter() - began
    return result
