"""Teacher/student statistics for ATM and OHB, gathered in ONNX Runtime on the calibration buffer.

Probed values: for every action-region q linear, the Softmax input it reaches (the attention
logits, scale and mask applied); for every action-region o linear, its output. Layers whose weight
is shared by the unrolled denoising steps pool their statistics over all steps, because one fold
into the shared weight serves every step.

Attention written as one node (ONNX Attention, com.microsoft MultiHeadAttention /
GroupQueryAttention) keeps its logits inside the op. A q linear reaching such a node's query
input (through the projection ops: head split, RoPE) is probed at `<output>/qvla_logits`, a value
that exists only in the probe session's clone of the graph: there the node is expanded, beside
itself, into its float-exact MatMul/scale/softcap/mask computation of the softmax input
(qvla_compiler.ir.fused_attention; GQA's K repeated to the query heads, so heads are axis 1 as
for the hand-written pattern). The compiled model keeps the node untouched. Forms the expansion
does not cover are in `Sites.skipped` (q linear name -> why) and get no ATM.

Logit std per head is accumulated as count / sum / sum of squares (float64) over unmasked entries
(> -1e4: masks are written as -inf or a very negative constant), heads being axis 1 (and any
further group axes) of a (B, H, ..., Tq, Tk) logit tensor.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.probes import run_with_probes
from qvla_compiler.ir import fused_attention
from qvla_compiler.ir import graph as g
from qvla_compiler.ir import ops
from qvla_compiler.ir.linear import LinearLayer, weight_key

_MASKED = -1e4
_MAX_HOPS = 24


def softmax_reached_from(value: ir.Value) -> ir.Node | None:
    """The first Softmax downstream of `value` (breadth first, a bounded number of hops)."""
    walk = g.walk_forward([value], through=lambda node: True, stop=lambda node: node.op_type == "Softmax",
                          max_depth=_MAX_HOPS)
    return walk.hits[0] if walk.hits else None


def fused_attention_reached_from(value: ir.Value) -> fused_attention.FusedAttention | None:
    """The fused attention node whose query input `value` reaches through the projection ops."""
    walk = g.walk_forward([value], through=lambda node: node.op_type in ops.PROJECTION_OPS,
                          stop=fused_attention.is_fused_attention, max_depth=_MAX_HOPS)
    for node in walk.hits:
        fa = fused_attention.describe(node)
        if fa.query is not None and fa.query in walk.reached:
            return fa
    return None


def logits_name(fa: fused_attention.FusedAttention) -> str:
    """The probe name of a fused attention's logits (a value of the expanded probe copy only)."""
    return f"{fa.output.name}/qvla_logits"


@dataclasses.dataclass
class Sites:
    """What to probe: logits per q weight, outputs per o weight (one value per denoising step).
    `fused`: logits probe name -> the fused attention output whose node computes them;
    `q_channels`: q weight key -> how many leading output channels are Q (a packed QKV
    projection); `skipped`: q linear name -> why its fused attention gets no logit statistics."""

    q: dict[str, LinearLayer]
    logits: dict[str, list[str]]
    o: dict[str, LinearLayer]
    o_outputs: dict[str, list[str]]
    fused: dict[str, str] = dataclasses.field(default_factory=dict)
    q_channels: dict[str, int] = dataclasses.field(default_factory=dict)
    skipped: dict[str, str] = dataclasses.field(default_factory=dict)

    def probe_names(self) -> list[str]:
        names = [n for v in self.logits.values() for n in v] + [n for v in self.o_outputs.values() for n in v]
        return list(dict.fromkeys(names))

    def expand_fused(self, graph: ir.Graph) -> None:
        """The probe session's hook (qvla_compiler.core.probes): expand the probed fused nodes."""
        fused_attention.expand_for_probes(graph, self.fused)


def packed_q_channels(layer: LinearLayer) -> int | None:
    """How many leading output channels of a packed projection are its Q part: the part picked by
    the selector (Slice, Split, or Gather of a parts-major Reshape (..., P, C/P), torch's in_proj)
    whose output is the left operand of QK^T. None when the Q part is not a leading block."""
    width, parts = layer.out_features, None
    walk = g.walk_forward([layer.output], lambda n: n.op_type in ops.LAYOUT_OPS | ops.CAST_OPS,
                          lambda n: n.op_type in ("Slice", "Split", "Gather"), max_depth=8)
    for node in walk.passed:
        if node.op_type == "Reshape":
            dims = _shape_tail(node.inputs[1])
            if len(dims) >= 2 and dims[-1] > 0 and dims[-2] > 0 and dims[-2] * dims[-1] == width and dims[-1] != width:
                parts = dims[-2]
            elif not dims or dims[-1] != width:
                return None  # a regrouping of the channels this rule does not follow
    for node in walk.hits:
        for k, out in enumerate(node.outputs):
            if not _is_query_operand(out):
                continue
            if node.op_type == "Gather" and parts is not None:
                index = g.constant_tensor(node.inputs[1])
                return width // parts if index is not None and index.size == 1 and int(index.numpy().ravel()[0]) == 0 else None
            if parts is None and node.op_type == "Slice" and _on_last_axis(node, 3):
                start, end = (g.constant_tensor(node.inputs[i]) for i in (1, 2))
                if start is not None and end is not None and start.size == end.size == 1 and int(start.numpy().ravel()[0]) == 0:
                    return min(int(end.numpy().ravel()[0]), width)
            if parts is None and node.op_type == "Split" and k == 0 and _on_last_axis(node, None):
                sizes = g.constant_tensor(node.inputs[1]) if len(node.inputs) > 1 else None
                return int(sizes.numpy().ravel()[0]) if sizes is not None else width // len(node.outputs)
            return None
    return None


def _shape_tail(value: ir.Value) -> list[int]:
    """The trailing dims of a Reshape target known as constants: all of a constant target, or the
    constant inputs ending a Concat (TorchScript writes x.shape[:-1] + (3, E) so)."""
    target = g.constant_tensor(value)
    if target is not None:
        return [int(d) for d in target.numpy().ravel()]
    node = value.producer()
    tail: list[int] = []
    if node is not None and node.op_type == "Concat":
        for part in reversed(node.inputs):
            tensor = g.constant_tensor(part)
            if tensor is None:
                break
            tail = [int(d) for d in tensor.numpy().ravel()] + tail
    return tail


def _on_last_axis(node: ir.Node, axes_input: int | None) -> bool:
    rank = len(node.inputs[0].shape) if node.inputs[0].shape is not None else None
    if axes_input is None:
        attr = node.attributes.get("axis")
        axes = [attr.as_int() if attr is not None else 0]
    else:
        tensor = g.constant_tensor(node.inputs[axes_input]) if len(node.inputs) > axes_input else None
        axes = [] if tensor is None else [int(a) for a in tensor.numpy().ravel()]
    return len(axes) == 1 and (axes[0] == -1 or (rank is not None and axes[0] == rank - 1))


def _is_query_operand(value: ir.Value) -> bool:
    """`value` reaches, through the projection ops, the left operand of a MatMul of two activations
    (QK^T) that feeds a Softmax."""
    walk = g.walk_forward([value], lambda n: n.op_type in ops.PROJECTION_OPS,
                          lambda n: n.op_type == "MatMul" and g.trace_weight(n.inputs[1]) is None, max_depth=24)
    return any(n.inputs[0] in walk.reached and n.inputs[1] not in walk.reached for n in walk.hits)


def find_sites(layers: list[LinearLayer]) -> Sites:
    sites = Sites({}, defaultdict(list), {}, defaultdict(list))
    for layer in layers:
        if layer.region != "action":
            continue
        key = weight_key(layer)
        if layer.role == "q":
            fa = fused_attention_reached_from(layer.output)
            if fa is not None:
                why = fused_attention.why_not_expandable(fa)
                q_channels = fused_attention.q_channels(fa, layer.out_features)
                if why is None and fa.packed and (q_channels is None or fa.query is not layer.output):
                    why = f"{fa.op} reads packed QKV that is not one linear's {layer.out_features} output channels"
                if why is not None:
                    sites.skipped[layer.name] = why
                    continue
                sites.q.setdefault(key, layer)
                sites.logits[key].append(logits_name(fa))
                sites.fused[logits_name(fa)] = fa.output.name
                if q_channels is not None:
                    sites.q_channels[key] = q_channels
                continue
            softmax = softmax_reached_from(layer.output)
            if softmax is not None:
                if layer.parts:  # packed QKV: alpha goes to the Q columns alone
                    q_channels = packed_q_channels(layer)
                    if q_channels is None:
                        sites.skipped[layer.name] = (f"packed {'/'.join(layer.parts)} projection whose Q part is not "
                                                     "its leading output channels")
                        continue
                    sites.q_channels[key] = q_channels
                sites.q.setdefault(key, layer)
                sites.logits[key].append(softmax.inputs[0].name)
        elif layer.role == "o":
            sites.o.setdefault(key, layer)
            sites.o_outputs[key].append(layer.output.name)
    return sites


class _Moments:
    def __init__(self):
        self.n = self.s = self.ss = 0.0

    def add(self, n, s, ss):
        self.n, self.s, self.ss = self.n + n, self.s + s, self.ss + ss

    def std(self):
        n = np.maximum(self.n, 1)
        return np.sqrt(np.maximum(self.ss / n - (self.s / n) ** 2, 0.0))

    def rms(self):
        return float(np.sqrt(self.ss / max(self.n, 1) + 1e-12))


@dataclasses.dataclass
class ScaleStats:
    logit_std: dict[str, np.ndarray]  # q weight key -> (heads,)
    output_rms: dict[str, float]  # o weight key -> RMS


class SiteStats:
    """Logit std per head and output RMS per site, from batches of probed values (`update`)."""

    def __init__(self, sites: Sites):
        self.sites = sites
        self.logit = {k: _Moments() for k in sites.logits}
        self.rms = {k: _Moments() for k in sites.o_outputs}
        self.owner = {n: k for k, names in sites.logits.items() for n in names}
        self.o_owner = {n: k for k, names in sites.o_outputs.items() for n in names}

    def update(self, values: dict[str, np.ndarray]) -> None:
        for name, v in values.items():
            if name in self.owner:
                v = v.astype(np.float64)
                heads = int(np.prod(v.shape[1:-2])) if v.ndim >= 4 else 1
                v = v.reshape(v.shape[0], heads, -1).transpose(1, 0, 2).reshape(heads, -1)
                keep = v > _MASKED
                x = np.where(keep, v, 0.0)
                self.logit[self.owner[name]].add(keep.sum(1), x.sum(1), (x * x).sum(1))
            if name in self.o_owner:
                v = v.astype(np.float64)
                self.rms[self.o_owner[name]].add(v.size, v.sum(), (v * v).sum())

    def stats(self) -> ScaleStats:
        return ScaleStats({k: m.std() for k, m in self.logit.items()}, {k: m.rms() for k, m in self.rms.items()})


def measure(model: ir.Model, sites: Sites, buffer: CalibrationBuffer, batch: int) -> ScaleStats:
    """One ORT pass over the buffer: logit std per head and output RMS per site."""
    observed = SiteStats(sites)
    run_with_probes(model, sites.probe_names(), buffer, batch, observed.update,
                    prepare=sites.expand_fused if sites.fused else None)
    return observed.stats()
