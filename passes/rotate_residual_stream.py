"""QuaRot-style rotation of a transformer's residual stream, folded into every linear around it.

For an orthogonal Q (C x C) and a residual stream h that only (a) is written by linears, constants,
embedding lookups and concatenations along the token axis, (b) is combined by Add, and (c) is read
by RMS norms and linears:

    write:  h' = h Q          W_out' = W_out Q, b' = b Q, table' = table Q, const' = const Q
    read:   y = norm(h) g W   with norm(x) = x / rms(x):  rms(h Q) = rms(h), so
            norm(h') = norm(h) Q  and  W' = Q^T diag(g) W, g' = 1

The rotated model computes the same function; every reader of the stream now sees rotated,
outlier-spread channels (the point: flat activation ranges before int4/int8 rounding). A stream
that reaches anything else (a LayerNorm, which subtracts the mean, a graph output, a non-linear
op) cannot be rotated; `plan_residual_rotation` then returns the reason instead of a plan.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import onnx_ir as ir

from qvla_compiler.ir.graph import is_constant
from qvla_compiler.ir.fold import rotate_input_channels, rotate_output_channels, scale_input_channels
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.producers import data_uses

_RMS_OPS = {"Pow", "Mul", "ReduceMean", "Add", "Sqrt", "Reciprocal", "Div", "Cast", "Identity"}
_TOKEN_OPS = {"Concat", "Slice", "Gather"}  # along a token axis: channels pass through unchanged
_RESHAPE_OPS = {"Unsqueeze", "Squeeze", "Reshape", "Expand"}  # fine while the channel axis stays last


def _rank(v: ir.Value) -> int:
    return len(v.shape) if v.shape is not None else -99


def _last_dim(v: ir.Value | None):
    if v is None or v.shape is None or len(v.shape) == 0:
        return None
    d = v.shape[-1]
    return d if isinstance(d, int) else None


class CannotRotate(Exception):
    pass


@dataclasses.dataclass
class ResidualRotationPlan:
    writers: list[LinearLayer] = dataclasses.field(default_factory=list)  # output columns x Q
    readers: list[tuple[LinearLayer, ir.Value | None]] = dataclasses.field(default_factory=list)  # (linear, gamma)
    constants: list[ir.Value] = dataclasses.field(default_factory=list)  # (..., C) constants x Q
    tables: list[ir.Value] = dataclasses.field(default_factory=list)  # embedding tables (V, C) x Q
    gammas: list[ir.Value] = dataclasses.field(default_factory=list)  # set to 1 after folding
    channels: int = 0


def _is_const(v: ir.Value | None) -> bool:
    return v is not None and v.const_value is not None and v.producer() is None


def _computed_only_from(value: ir.Value, x: ir.Value) -> bool:
    """True when `value` is computed from `x` (and constants) by RMS-norm ops alone."""
    seen, stack = set(), [value]
    while stack:
        v = stack.pop()
        if v is x or is_constant(v):  # scalars (eps, 1) may be Constant nodes
            continue
        p = v.producer()
        if p is None or p.op_type not in _RMS_OPS or len(seen) > 16:
            return False
        if id(p) not in seen:
            seen.add(id(p))
            stack.extend(i for i in p.inputs if i is not None)
    return True


def _rms_source(normed: ir.Value) -> ir.Value | None:
    """x for normed = x * f(x) or x / f(x) with f made of RMS-norm ops (x / rms(x)), else None."""
    p = normed.producer()
    if p is None or p.op_type not in ("Mul", "Div") or len(p.inputs) != 2:
        return None
    candidates = [p.inputs[0]] if p.op_type == "Div" else list(p.inputs)
    for x in candidates:
        other = p.inputs[1] if x is p.inputs[0] else p.inputs[0]
        if x is not None and other is not None and not is_constant(other) and _computed_only_from(other, x):
            return x
    return None


class _Planner:
    def __init__(self, layers: list[LinearLayer], channels: int):
        self.by_output = {l.output.name: l for l in layers}
        self.by_node = {id(l.node): l for l in layers}
        self.plan = ResidualRotationPlan(channels=channels)
        self.rotated: set[int] = set()
        self.pending: list[ir.Value] = []

    def produce(self, v: ir.Value) -> None:
        """Make `v` hold h Q by folding Q into whatever writes it."""
        if id(v) in self.rotated:
            return
        self.rotated.add(id(v))
        self.pending.append(v)
        p, c = v.producer(), self.plan.channels
        if v.name in self.by_output and self.by_output[v.name].out_features == c:
            self.plan.writers.append(self.by_output[v.name])
        elif _is_const(v) and v.const_value.shape[-1] == c:
            self.plan.constants.append(v)
        elif p is not None and p.op_type == "Add":
            for i in p.inputs:
                self.produce(i)
        elif p is not None and p.op_type == "Concat" and p.attributes.get_int("axis", 0) not in (-1, _rank(v) - 1):
            for i in p.inputs:
                self.produce(i)
        elif p is not None and p.op_type in _RESHAPE_OPS and _last_dim(p.inputs[0]) == c and _last_dim(v) == c:
            self.produce(p.inputs[0])
        elif p is not None and p.op_type == "Gather" and _is_const(p.inputs[0]) and p.attributes.get_int("axis", 0) == 0:
            self.plan.tables.append(p.inputs[0])
        else:
            raise CannotRotate(f"the stream value {v.name} is produced by {p.op_type if p else 'a graph input'}")

    def consume(self, v: ir.Value) -> None:
        """Every reader of a rotated value must undo Q or pass it on."""
        if v.is_graph_output():
            raise CannotRotate(f"the stream value {v.name} is a graph output")
        for use in data_uses(v):
            node = use.node
            layer = self.by_node.get(id(node))
            if layer is not None and use.idx == 0:
                self.plan.readers.append((layer, None))
            elif node.op_type == "Add":
                self.produce(node.inputs[1 - use.idx])
                self.produce(node.outputs[0])
            elif node.op_type == "Concat" and node.attributes.get_int("axis", 0) not in (-1, _rank(v) - 1):
                for i in node.inputs:
                    self.produce(i)
                self.produce(node.outputs[0])
            elif node.op_type in _TOKEN_OPS and use.idx == 0 and node.attributes.get_int("axis", 0) not in (-1, _rank(v) - 1):
                self.produce_passthrough(node.outputs[0])
            elif node.op_type in _RESHAPE_OPS and use.idx == 0 and _last_dim(node.outputs[0]) == self.plan.channels:
                self.produce_passthrough(node.outputs[0])
            elif node.op_type in _RMS_OPS:
                self._norm_readers(v, node)
            else:
                raise CannotRotate(f"the stream value {v.name} is read by {node.op_type}")

    def produce_passthrough(self, v: ir.Value) -> None:
        if id(v) not in self.rotated:
            self.rotated.add(id(v))
            self.pending.append(v)

    def _norm_readers(self, h: ir.Value, first: ir.Node) -> None:
        # Find the gamma Mul whose other operand is an RMS normalisation of h.
        for out in first.outputs:
            for node in _downstream(out, 6):
                if node.op_type != "Mul":
                    continue
                gamma = next((i for i in node.inputs if _is_const(i) and i.const_value.shape[-1:] == (self.plan.channels,)), None)
                normed = next((i for i in node.inputs if i is not gamma), None)
                if gamma is not None and normed is not None and _rms_source(normed) is h:
                    self.plan.gammas.append(gamma)
                    for use in data_uses(node.outputs[0]):
                        layer = self.by_node.get(id(use.node))
                        if layer is None or use.idx != 0:
                            raise CannotRotate(f"the norm output {node.outputs[0].name} is read by {use.node.op_type}")
                        self.plan.readers.append((layer, gamma))
                    return
        raise CannotRotate(f"{h.name} is read by a {first.op_type} that is not an RMS norm with a weight")


def _downstream(v: ir.Value, depth: int):
    frontier = [v]
    for _ in range(depth):
        nxt = []
        for x in frontier:
            for use in x.uses():
                yield use.node
                nxt.extend(use.node.outputs)
        frontier = nxt


def plan_residual_rotation(stream: ir.Value, layers: list[LinearLayer], channels: int) -> ResidualRotationPlan:
    planner = _Planner(layers, channels)
    planner.produce(stream)
    while planner.pending:
        planner.consume(planner.pending.pop())
    plan = planner.plan
    plan.gammas = list({id(g): g for g in plan.gammas}.values())
    plan.readers = list({id(l.node): (l, g) for l, g in plan.readers}.values())
    plan.writers = list({id(l.node): l for l in plan.writers}.values())
    return plan


class RotateResidualStreamPass(ir.passes.InPlacePass):
    def __init__(self, plan: ResidualRotationPlan, rotation: np.ndarray):
        super().__init__()
        self.plan, self.q = plan, rotation

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        q, plan = self.q, self.plan
        for layer in plan.writers:
            rotate_output_channels(layer.node, layer.bias, q)
        for layer, gamma in plan.readers:
            if gamma is not None:
                scale_input_channels(layer.node, gamma.const_value.numpy().reshape(-1))
            rotate_input_channels(layer.node, q)
        for value in plan.constants + plan.tables:
            arr = value.const_value.numpy()
            value.const_value = ir.tensor((arr.astype(np.float64) @ q).astype(arr.dtype), name=value.name)
        for gamma in plan.gammas:
            arr = gamma.const_value.numpy()
            gamma.const_value = ir.tensor(np.ones_like(arr), name=gamma.name)
        return ir.passes.PassResult(model, modified=True)
