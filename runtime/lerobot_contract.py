"""What the LeRobot side of qvla shares: a policy folder's type and config, and the export's contract.

The export (models/lerobot.py, ``qvla-export --lerobot``) writes ``contract.json``; the runner,
qvla-calib and qvla-eval (runtime/lerobot_runner.py) read it. Kept in runtime/ so the runtime never
imports models/.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

from qvla_compiler.core.errors import QvlaInputError

from .lerobot_env import import_lerobot

CONTRACT = "contract.json"
CONTRACT_FORMAT = "qvla-lerobot/1"
SUPPORTED = ("smolvla", "pi0", "pi05")
CONFIG_MODULES = {"smolvla": "lerobot.policies.smolvla.configuration_smolvla",
                  "pi0": "lerobot.policies.pi0.configuration_pi0",
                  "pi05": "lerobot.policies.pi05.configuration_pi05"}
# LeRobot builds GR00T from the hub's nvidia/GR00T-N1.5-3B (GR00TPolicy.__init__), whatever the folder holds
NOT_OFFLINE = {"groot": "LeRobot builds it from the hub's nvidia/GR00T-N1.5-3B, not from the folder, so it cannot "
                        "be read offline; bench/real_graphs exports its graphs from config objects"}


def read_policy_type(folder: str | os.PathLike) -> str:
    """The policy type of a LeRobot pretrained folder, or QvlaInputError naming what is missing."""
    folder = Path(folder)
    if not folder.is_dir():
        raise QvlaInputError(f"--lerobot {folder}: no such folder")
    config = folder / "config.json"
    if not config.is_file():
        raise QvlaInputError(f"--lerobot {folder}: no config.json (a LeRobot policy folder holds config.json and "
                             "model.safetensors, as policy.save_pretrained(DIR) writes them)")
    try:
        kind = json.loads(config.read_text()).get("type")
    except (OSError, ValueError, AttributeError) as exc:
        raise QvlaInputError(f"--lerobot {config}: not a JSON object ({type(exc).__name__}: {exc})") from None
    if not kind:
        raise QvlaInputError(f"--lerobot {config}: no policy \"type\"")
    if kind not in SUPPORTED:
        later = f" ({NOT_OFFLINE[kind]})" if kind in NOT_OFFLINE else ""
        raise QvlaInputError(f"--lerobot {folder}: policy type {kind!r} is not supported{later}; "
                             f"supported: {', '.join(SUPPORTED)}")
    if not (folder / "model.safetensors").is_file():
        raise QvlaInputError(f"--lerobot {folder}: no model.safetensors (the policy's weights)")
    return kind


def load_config(folder: str | os.PathLike):
    """The policy's LeRobot config (PreTrainedConfig subclass), device cpu."""
    kind = read_policy_type(folder)
    import_lerobot()
    from lerobot.configs.policies import PreTrainedConfig  # optional: the lerobot extra

    importlib.import_module(CONFIG_MODULES[kind])  # registers the type's config class with draccus

    try:
        config = PreTrainedConfig.from_pretrained(str(folder))
    except Exception as exc:  # draccus: a field the installed LeRobot does not know, a bad value
        raise QvlaInputError(f"--lerobot {folder}/config.json: LeRobot cannot read it ({type(exc).__name__}: "
                             f"{' '.join(str(exc).split())[:300]})") from None
    config.device = "cpu"
    return config


def load_contract(path: str | os.PathLike) -> tuple[dict, Path]:
    """(contract, the folder its graph files are relative to) from an export folder or its contract.json."""
    path = Path(path)
    file = path / CONTRACT if path.is_dir() else path
    if not file.is_file():
        raise QvlaInputError(f"{path}: no {CONTRACT} (the folder `qvla-export --lerobot DIR -o OUT` writes)")
    try:
        contract = json.loads(file.read_text())
    except (OSError, ValueError) as exc:
        raise QvlaInputError(f"{file}: not a JSON file ({type(exc).__name__}: {exc})") from None
    if not isinstance(contract, dict) or contract.get("format") != CONTRACT_FORMAT:
        raise QvlaInputError(f"{file}: not a qvla LeRobot contract (format {CONTRACT_FORMAT})")
    return contract, file.parent
