"""QuaRot-style rotation of a transformer's residual stream, folded into every linear around it.

For an orthogonal Q (C x C) and a residual stream h that only (a) is written by linears, constants,
embedding lookups and concatenations along the token axis, (b) is combined by Add, and (c) is read
by RMS norms and linears:

    write:  h' = h Q          W_out' = W_out Q, b' = b Q, table' = table Q, const' = const Q
    read:   y = norm(h) g W   with norm(x) = x / rms(x):  rms(h Q) = rms(h), so
            norm(h') = norm(h) Q  and  W' = Q^T diag(g) W, g' = 1

The rotated model computes the same function; every reader of the stream now sees rotated,
outlier-spread channels (flat activation ranges before int4/int8 rounding). A stream that reaches
anything else (a LayerNorm, which subtracts the mean, a graph output, a non-linear op) cannot be
rotated; `plan_residual_rotation` then raises CannotRotate with the reason.

On a compile (RotateResidualStream): the stream is the one the first selected, RMS-normed backbone
linear reads; Q is block-diagonal over the whole width (one block: a Hadamard or seeded random
orthogonal C x C). The rotated model is run in ORT on a few buffer samples and the rotation undone
if the outputs moved (a stream that is not purely RMS-normed), the reason going to the report.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.core.probes import make_session
from qvla_compiler.core.rotation import block_diagonal_rotation
from qvla_compiler.ir import graph as g
from qvla_compiler.ir import ops
from qvla_compiler.ir.results import CompileInputs, CompilePass, Results, Roles, Selection
from qvla_compiler.ir.fold import rotate_input_channels, rotate_output_channels, scale_input_channels
from qvla_compiler.ir.linear import LinearLayer, by_output
from qvla_compiler.ir.producers import data_uses, find_producer

_VERIFY_SAMPLES = 4
_VERIFY_TOL = 1e-4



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


def _computed_only_from(value: ir.Value, x: ir.Value) -> bool:
    """True when `value` is computed from `x` (and constants) by RMS-norm ops alone."""
    seen, stack = set(), [value]
    while stack:
        v = stack.pop()
        if v is x or g.is_constant(v):  # scalars (eps, 1) may be Constant nodes
            continue
        p = v.producer()
        if p is None or p.op_type not in ops.RMS_OPS or len(seen) > 16:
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
        if x is not None and other is not None and not g.is_constant(other) and _computed_only_from(other, x):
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
        elif g.is_initializer_constant(v) and v.const_value.shape[-1] == c:
            self.plan.constants.append(v)
        elif p is not None and p.op_type == "Add":
            for i in p.inputs:
                self.produce(i)
        elif p is not None and p.op_type == "Concat" and p.attributes.get_int("axis", 0) not in (-1, _rank(v) - 1):
            for i in p.inputs:
                self.produce(i)
        elif p is not None and p.op_type in ops.CHANNEL_LAST_RESHAPE_OPS and _last_dim(p.inputs[0]) == c and _last_dim(v) == c:
            self.produce(p.inputs[0])
        elif p is not None and p.op_type == "Gather" and g.is_initializer_constant(p.inputs[0]) and p.attributes.get_int("axis", 0) == 0:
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
            elif node.op_type in ops.TOKEN_OPS and use.idx == 0 and node.attributes.get_int("axis", 0) not in (-1, _rank(v) - 1):
                self.produce_passthrough(node.outputs[0])
            elif node.op_type in ops.CHANNEL_LAST_RESHAPE_OPS and use.idx == 0 and _last_dim(node.outputs[0]) == self.plan.channels:
                self.produce_passthrough(node.outputs[0])
            elif node.op_type in ops.RMS_OPS:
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
            for node in g.walk_forward([out], through=lambda n: True, stop=lambda n: False, max_depth=6).passed:
                if node.op_type != "Mul":
                    continue
                gamma = next((i for i in node.inputs if g.is_initializer_constant(i) and i.const_value.shape[-1:] == (self.plan.channels,)), None)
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


class RotateResidualStream(CompilePass):
    """The whole transform on a compile: plan the rotation of the stream the selected backbone
    linears read, fold it, verify in ORT, undo it if the outputs moved; the report says why not."""

    reads = (CompileInputs, Roles, Selection)
    writes = (Selection,)  # the transforms records

    def __init__(self, results: Results, seed: int = 0):
        super().__init__(results)
        self.seed = seed

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        if self.results.buffer is None or not self.results.config.rotate_residual:
            return ir.passes.PassResult(model, modified=False)
        on_stream, why = self._rotate(model)
        for name, t in self.results[Selection].transforms.items():
            if name in on_stream:
                t.update(rotated=True, rotate_into="residual stream")
            if why:
                t["residual_rotation"] = why
        return ir.passes.PassResult(model, modified=bool(on_stream))

    def _rotate(self, model: ir.Model) -> tuple[set[str], str | None]:
        """The names of linears now reading the rotated stream, or the reason nothing was rotated."""
        layers, buffer = self.results[Roles].layers, self.results.buffer
        outputs = by_output(layers)
        seeds = []
        for l in self.results[Selection].selected:
            p = find_producer(l.input, l.in_features, outputs)
            if l.region == "llm" and p.kind == "norm" and p.beta is None:
                normed = next(i for i in l.input.producer().inputs if i is not p.gamma)
                seeds.append((l.in_features, _rms_source(normed)))
        seeds = [(c, h) for c, h in seeds if h is not None]
        if not seeds:
            return set(), "no RMS-normed backbone stream found"
        channels, stream = seeds[0]
        try:
            plan = plan_residual_rotation(stream, layers, channels)
        except CannotRotate as exc:
            return set(), f"residual stream not rotated: {exc}"
        feeds = next(buffer.batches(_VERIFY_SAMPLES))
        before = make_session(model, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC).run(None, feeds)
        saved = {name: v.const_value for name, v in model.graph.initializers.items()}
        RotateResidualStreamPass(plan, block_diagonal_rotation(channels, channels, self.seed))(model)
        after = make_session(model, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC).run(None, feeds)
        err = max(float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)) for a, b in zip(after, before))
        if err > _VERIFY_TOL:
            for name, tensor in saved.items():
                model.graph.initializers[name].const_value = tensor
            return set(), f"residual rotation changed the outputs by {err:.1e} (not a pure RMS-norm stream): undone"
        return {l.name for l, _ in plan.readers}, None
