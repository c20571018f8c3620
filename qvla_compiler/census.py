"""Which kernel each linear really runs as: read from ONNX Runtime's optimized graph.

ORT rewrites the graph at session creation (fusions, constant folding), so the op a linear ends on
is only known after that. We ask ORT to dump its optimized model (`optimized_model_filepath`) and
look up the node that produces each linear's output tensor, a name every fusion keeps. A linear
may name more than one tensor: a bias Add ORT folds into the kernel (its bias a Cast of a constant,
which ORT folds first) leaves only the Add's output, and in a QDQ graph ORT may fuse the MatMul
alone into an integer kernel and keep the bias Add in float, so the MatMul's own output is where
the kernel shows. The census takes the first of a linear's names written by an integer kernel,
else the first ORT's graph has.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence

import onnx
import onnx_ir as ir

from qvla_compiler.core.probes import make_session

INTEGER_KERNELS = frozenset(
    {"MatMulIntegerToFloat", "QLinearMatMul", "MatMulInteger", "MatMulNBits", "DynamicQuantizeMatMul", "QGemm"}
)


def kernels_in_ort(model: ir.Model, outputs: Mapping[str, str | Sequence[str]]) -> dict[str, str]:
    """Map each key of `outputs` (layer -> output tensor name, or several names) to the op type
    producing them in ORT's optimized graph (module docstring; "?": none of them is there)."""
    with tempfile.TemporaryDirectory(prefix="qvla-census-") as tmp:
        path = os.path.join(tmp, "optimized.onnx")
        make_session(model, threads=1, optimized_path=path)
        optimized = onnx.load(path, load_external_data=False)
    producer = {out: node.op_type for node in optimized.graph.node for out in node.output}
    def kernel(names) -> str:
        found = [producer[n] for n in ([names] if isinstance(names, str) else names) if n in producer]
        return next((k for k in found if k in INTEGER_KERNELS), found[0] if found else "?")

    return {layer: kernel(names) for layer, names in outputs.items()}
