"""The bundled VLA policy (GR00T-N1.5-shaped, PyTorch), its training, its ONNX export and the
``qvla-demo`` app.

The ONNX policy I/O contract (inputs, chunk length H, executed steps, ``policy_inputs``) belongs
to the runtime that runs it: qvla_compiler.runtime.contract (runtime/contract.py). Its names are
re-exported here for the model code.
"""

from __future__ import annotations

from qvla_compiler.runtime.contract import CHUNK, EXECUTE, MAX_TOKENS, USE_WRIST, image_to_input, policy_inputs

__all__ = ["CHUNK", "EXECUTE", "MAX_TOKENS", "USE_WRIST", "policy_inputs", "image_to_input"]
