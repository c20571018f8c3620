"""The offline environment (no hub access, the torchvision stub): the package's, qvla_compiler/runtime/lerobot_env.py."""

from qvla_compiler.runtime.lerobot_env import LEROBOT_VERSION, lerobot_available, prepare_offline_imports

__all__ = ["LEROBOT_VERSION", "lerobot_available", "prepare_offline_imports"]
