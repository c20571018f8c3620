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
from collections.abc import Mapping, Sequence

import onnx
import onnx_ir as ir

from qvla_compiler.core import leftovers
from qvla_compiler.core.probes import make_session
from qvla_compiler.ir import graph as g
from qvla_compiler.ir.linear import LinearLayer

INTEGER_KERNELS = frozenset(
    {"MatMulIntegerToFloat", "QLinearMatMul", "MatMulInteger", "MatMulNBits", "DynamicQuantizeMatMul", "QGemm"}
)


def kernels_in_ort(model: ir.Model, outputs: Mapping[str, str | Sequence[str]]) -> dict[str, str]:
    """Map each key of `outputs` (layer -> output tensor name, or several names) to the op type
    producing them in ORT's optimized graph (module docstring; "?": none of them is there)."""
    with leftovers.temporary_directory("qvla-census-") as tmp:
        path = os.path.join(tmp, "optimized.onnx")
        make_session(model, threads=1, optimized_path=path)
        optimized = onnx.load(path, load_external_data=False)
    producer = {out: node.op_type for node in optimized.graph.node for out in node.output}
    def kernel(names) -> str:
        found = [producer[n] for n in ([names] if isinstance(names, str) else names) if n in producer]
        return next((k for k in found if k in INTEGER_KERNELS), found[0] if found else "?")

    return {layer: kernel(names) for layer, names in outputs.items()}


def census_names(model: ir.Model, layers: Sequence[LinearLayer], outputs: Mapping[str, str]) -> dict[str, list[str]]:
    """Where each linear's kernel can show in ORT's graph (module docstring): its output, the
    output of a bias Add reading it alone when the bias is a constant behind a Cast, and the
    MatMul's own output."""
    produced = {v.name: v for node in model.graph for v in node.outputs}
    names = {}
    for layer in layers:
        name = outputs[layer.node.name]
        value, choices = produced.get(name), [name]
        users = list(value.uses()) if value is not None else []
        if len(users) == 1 and users[0].node.op_type == "Add":
            add = users[0].node
            if g.is_cast_constant(add.inputs[1 - users[0].idx]):
                choices.append(add.outputs[0].name)
        own = layer.node.outputs[0].name if layer.node.graph is model.graph else None
        if own and own not in choices:
            choices.append(own)
        names[layer.node.name] = choices
    return names
