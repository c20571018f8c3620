"""The layout's selection: which linears are quantized, by (region, role) as the roles pass found.

    selected = [l for l in layers if config.selects(l.region, l.role)]

METHOD.md's default layout quantizes every backbone linear and the action head's MLPs; the action
head's q/k/v/o, the vision tower, the io projections and every `other` linear stay float. An
empty selection is bad input (the layout names nothing this graph has), usually because no input
was recognised as the noise x_t, so nothing is in the action region: the error says so (or, for a
graph whose every linear reads the images alone, a vision tower by itself, that no layout
quantizes that region).
"""

from __future__ import annotations

from collections import Counter

import onnx_ir as ir

from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir import graph as g
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.results import CompileInputs, CompilePass, Roles, Selection


class SelectLinears(CompilePass):
    """Check the selection and open a `transforms` record per selected linear."""

    reads = (CompileInputs, Roles)
    writes = (Selection,)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        inputs, roles = self.results.inputs, self.results[Roles]
        config = inputs.config
        selection = Selection.of(roles, config)
        selected = selection.selected
        if not selected:
            raise QvlaInputError(f"layout {config.layout!r} selects none of the {len(roles.layers)} linears found"
                                 + ("" if inputs.noise_input else no_noise_hint(model, roles.layers)))
        if config.act_bits is not None and inputs.buffer is None:
            raise QvlaInputError(f"{config.bits} quantizes activations: a calibration buffer (--calib) is required")
        if config.weights == "gptq" and inputs.buffer is None:
            raise QvlaInputError("--weights gptq rounds by the calibration inputs' Hessian: a calibration buffer (--calib) "
                                 "is required")
        self.results.put(selection)
        return ir.passes.PassResult(model, modified=False)


def no_noise_hint(model: ir.Model, layers: list[LinearLayer]) -> str:
    """Why nothing may be in the action region: no input was recognised as the noise x_t. Or, when
    no input could be it (every fed input is an image) or every linear reads the images alone (a
    vision tower by itself), and none is in the llm region: that the linears are in regions no
    layout quantizes, which no noise input would change."""
    if any(l.region == "action" for l in layers):
        return ""
    graph = model.graph
    fed = [v for v in graph.inputs if v.name not in graph.initializers]
    images = g.policy_inputs(graph).images
    could_be_noise = [v for v in fed if v not in images and v.dtype is not None and v.dtype.is_floating_point()]
    regions = Counter(l.region for l in layers)
    if layers and "llm" not in regions and (set(regions) == {"vision"} or not could_be_noise):
        counts = ", ".join(f"{n} {region}" for region, n in sorted(regions.items(), key=lambda kv: -kv[1]))
        why = (f"its inputs ({', '.join(str(v.name) for v in fed)}) are images, no token ids or noise" if not could_be_noise
               else "they read the images alone")
        return (f"; the graph's only linears are in regions no layout quantizes ({counts}; the layouts quantize the "
                f"llm and action regions): {why}")
    names = ", ".join(str(v.name) for v in fed)
    return f"; no linear reads a noise input (none recognised among {names}): name it with --noise-input NAME"
