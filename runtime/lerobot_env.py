"""LeRobot's import environment here: offline, and the one shim this project needs (documented).

LeRobot 0.4.4 is the newest release for Python 3.11 (0.6.x needs Python 3.12). It pins torch<2.11
and torchvision<0.26, so it is installed with ``--no-deps`` beside the CPU torch 2.13 (``pip install
-e ".[lerobot]" && pip install --no-deps lerobot==0.4.4``; pyproject's ``lerobot`` extra carries the
rest of its dependencies). That leaves two pieces of its environment that cannot be installed:

- **torchvision**: the only wheels reachable for torch 2.13 are CUDA builds that fail to register
  their ops on the CPU torch, and lerobot imports torchvision at module level. When the installed
  torchvision cannot load (or none is), an import stub stands in for it: every attribute is a
  sub-module or a class that raises when used, except ``torchvision.transforms.ToTensor``, the one
  call on the path that reads a LeRobotDataset's PNG frames (PIL RGB image -> float32 CHW in [0, 1],
  torchvision's own definition), and ``torchvision.io.VideoReader`` with the "pyav" backend, over
  PyAV (LeRobot decodes a video dataset's frames through it when torchcodec is absent).

- **openpi's transformers**: LeRobot's pi0 / pi0.5 need transformers patched by openpi's
  ``transformers_replace`` (a git branch, not on PyPI): adaptive RMSNorm, gated residuals, attention
  that reads a prefix K/V cache without updating it. ``qvla_compiler.models.openpi_gemma`` adds exactly
  these to transformers' Gemma classes when a pi policy is built (the export only; the runner never
  builds the PyTorch model).

And one LeRobot call that reads more than it uses:

- **SmolVLA's VLM processor**: ``SmolVLMWithExpertModel`` loads ``AutoProcessor`` of the VLM (an
  image and a video processor, num2words and torchvision) and reads only its tokenizer's two special
  token ids. While a SmolVLA is built (``smolvla_processor_as_tokenizer``) the processor is the
  VLM's tokenizer alone (``AutoTokenizer`` of ``vlm_model_name``: a hub id in the local cache, or a
  local folder).

No hub access: HF_HUB_OFFLINE / TRANSFORMERS_OFFLINE / HF_DATASETS_OFFLINE are set (unless already set).
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import os
import sys
import types
from importlib.metadata import version as dist_version

import numpy as np

from qvla_compiler.core.errors import QvlaInputError

LEROBOT_VERSION = "0.4.4"


def _to_tensor_class():
    class ToTensor:
        """torchvision.transforms.ToTensor for PIL images and HWC uint8 arrays: float32 CHW in [0, 1]."""

        def __call__(self, pic):
            import torch  # optional: the runtime never imports torch unless a LeRobot policy is run

            if hasattr(pic, "convert"):  # PIL image
                pic = np.asarray(pic.convert("RGB") if pic.mode not in ("L", "RGB") else pic)
            array = np.asarray(pic)
            if array.ndim == 2:
                array = array[:, :, None]
            scale = 255.0 if array.dtype == np.uint8 else 1.0
            return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1), dtype=np.float32) / scale)

    return ToTensor


def _video_reader_class():
    class VideoReader:
        """torchvision.io.VideoReader(path, "video") with its "pyav" backend, over PyAV (the lerobot
        extra's av): seek(seconds) to the key frame at or before it, then iteration of {"data": uint8
        (C, H, W) tensor, "pts": seconds}, ``container`` the open file. What LeRobot's
        decode_video_frames_torchvision reads."""

        def __init__(self, path, stream: str = "video"):
            import av  # optional: the lerobot extra

            self.container = av.open(str(path))
            self.stream = self.container.streams.video[0]

        def seek(self, seconds: float, keyframes_only: bool = True):
            self.container.seek(int(seconds / self.stream.time_base), stream=self.stream, backward=True,
                                any_frame=not keyframes_only)
            return self

        def __iter__(self):
            import torch  # optional: the runtime never imports torch unless a LeRobot policy is run

            for frame in self.container.decode(self.stream):
                rgb = frame.to_ndarray(format="rgb24").transpose(2, 0, 1)
                yield {"data": torch.from_numpy(np.ascontiguousarray(rgb)), "pts": float(frame.pts * self.stream.time_base)}

    return VideoReader


# What the stub provides for real (module -> {attribute: factory of the value}).
_WORKING = {"torchvision.transforms": {"ToTensor": _to_tensor_class},
            "torchvision": {"set_video_backend": lambda: (lambda backend: None)},
            "torchvision.io": {"VideoReader": _video_reader_class}}


class _StubModule(types.ModuleType):
    """A module whose every attribute is a sub-module or a class that raises when instantiated."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        working = _WORKING.get(self.__name__, {})
        if name in working:
            value = working[name]()
        elif name[:1].isupper():
            def unavailable(*_args, _where=f"{self.__name__}.{name}", **_kwargs):
                raise RuntimeError(f"{_where} is not available: torchvision is stubbed "
                                   "(qvla_compiler/runtime/lerobot_env.py)")
            value = type(name, (), {"__init__": unavailable})
        else:
            value = _StubModule(f"{self.__name__}.{name}")
            value.__path__ = []
        setattr(self, name, value)
        return value


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self, root: str):
        self.root = root

    def find_spec(self, fullname, path, target=None):
        if fullname == self.root or fullname.startswith(self.root + "."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        pass


def prepare_offline_imports() -> None:
    """No hub access; a torchvision stub when the installed one cannot load (or none is)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    if any(isinstance(f, _StubFinder) for f in sys.meta_path):
        return
    try:
        import torchvision  # noqa: F401  # optional: what this module stands in for when it cannot load
    except Exception:  # missing, or a CUDA build failing to register its ops on the CPU torch
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        sys.meta_path.insert(0, _StubFinder("torchvision"))


def lerobot_available() -> str | None:
    """None when lerobot (the version this project targets) imports, else the reason it does not."""
    prepare_offline_imports()
    try:
        import lerobot  # optional: the lerobot extra
    except Exception as exc:
        return f"lerobot is not importable: {type(exc).__name__}: {exc}"
    version = getattr(lerobot, "__version__", None)
    if version is None:
        version = dist_version("lerobot")
    if version != LEROBOT_VERSION:
        return f"lerobot {version} is installed; qvla targets {LEROBOT_VERSION}"
    return None


def import_lerobot():
    """lerobot, imported in this environment (any version; 0.4.4 is the one tested); QvlaInputError
    (exit 2) naming the install when it does not import."""
    prepare_offline_imports()
    try:
        import lerobot  # optional: the lerobot extra
    except Exception as exc:
        raise QvlaInputError(f"lerobot is not importable ({type(exc).__name__}: {exc}); install it with: "
                             f"pip install -e \".[lerobot]\" && pip install --no-deps lerobot=={LEROBOT_VERSION}") from None
    return lerobot


@contextlib.contextmanager
def smolvla_processor_as_tokenizer():
    """While a SmolVLA is built: AutoProcessor.from_pretrained(vlm) gives the VLM's tokenizer alone
    (the only part SmolVLA reads)."""
    from lerobot.policies.smolvla import smolvlm_with_expert as swe  # optional: the lerobot extra
    from transformers import AutoTokenizer  # optional: the lerobot extra

    def from_pretrained(name, *args, **kwargs):
        return types.SimpleNamespace(tokenizer=AutoTokenizer.from_pretrained(name))

    old = swe.AutoProcessor
    swe.AutoProcessor = types.SimpleNamespace(from_pretrained=from_pretrained)
    try:
        yield
    finally:
        swe.AutoProcessor = old


@contextlib.contextmanager
def patched(obj, name, value):
    """``obj.name = value`` inside the block, restored after it."""
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)
