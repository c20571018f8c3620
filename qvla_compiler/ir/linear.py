"""A linear layer as the compiler sees it: y = X W (+ b), found in the graph by
passes/find_layer_roles.py and read by every later pass.

    node       the MatMul or Gemm computing X W; X = node.inputs[0]
    weight     the rank-2 constant W is read from (maybe behind Identity/Cast and one Transpose)
    transposed whether that constant is stored (N, K) rather than (K, N)
    bias       Gemm's C, or the constant of the single Add after a MatMul (`bias_add`)
    parts      the sides of attention a packed projection's output is split into ((): not packed)
    output     the layer's result: the bias Add's output when there is one, else the node's

Unrolled denoising steps that read one stored weight are one quantization group: `weight_key`
names it, so one weight gets one set of integer values and scales, whichever step is looked at.
"""

from __future__ import annotations

import dataclasses

import onnx_ir as ir

ROLES = ("q", "k", "v", "o", "mlp", "other")
REGIONS = ("vision", "llm", "action", "io")


@dataclasses.dataclass
class LinearLayer:
    node: ir.Node
    weight: ir.Value
    weight_transpose: ir.Node | None
    transposed: bool
    bias: ir.Value | None
    bias_add: ir.Node | None
    role: str
    region: str
    step: int | None
    name: str
    in_features: int
    out_features: int
    # a packed projection (one weight whose output is split into q, k and v, or k and v): the
    # attention sides its output reaches, in q/k/v order; its role is the first of them
    parts: tuple[str, ...] = ()
    # which of find_layer_roles.RULES gave the role
    rule: str = "unmatched"

    @property
    def input(self) -> ir.Value:
        return self.node.inputs[0]

    @property
    def output(self) -> ir.Value:
        """The linear's result, after its bias Add when there is one."""
        return (self.bias_add or self.node).outputs[0]

    @property
    def weight_key(self) -> str:
        """The quantization group: every step copy reading this stored weight shares it."""
        return self.weight.name or self.node.name


def weight_key(layer: LinearLayer) -> str:
    return layer.weight_key


def by_output(layers) -> dict[str, LinearLayer]:
    """Layers keyed by the name of their output tensor."""
    return {l.output.name: l for l in layers}
