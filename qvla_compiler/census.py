"""Which kernel each linear really runs as: read from ONNX Runtime's optimized graph.

ORT rewrites the graph at session creation (fusions, constant folding), so the op a linear ends on
is only known after that. We ask ORT to dump its optimized model (`optimized_model_filepath`) and
look up the node that produces each linear's output tensor, a name every fusion keeps.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping

import onnx
import onnx_ir as ir

from qvla_compiler.core.probes import make_session

INTEGER_KERNELS = frozenset(
    {"MatMulIntegerToFloat", "QLinearMatMul", "MatMulInteger", "MatMulNBits", "DynamicQuantizeMatMul", "QGemm"}
)


def kernels_in_ort(model: ir.Model, outputs: Mapping[str, str]) -> dict[str, str]:
    """Map each key of `outputs` (layer -> output tensor name) to the op type producing it in ORT."""
    with tempfile.TemporaryDirectory(prefix="qvla-census-") as tmp:
        path = os.path.join(tmp, "optimized.onnx")
        make_session(model, threads=1, optimized_path=path)
        optimized = onnx.load(path, load_external_data=False)
    producer = {out: node.op_type for node in optimized.graph.node for out in node.output}
    return {layer: producer.get(name, "?") for layer, name in outputs.items()}
