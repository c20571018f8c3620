"""Lower canonical QDQ linears to the kernels ONNX Runtime's CPU provider runs in integer.

Measured on this machine (bench/kernels.py): ORT's own QDQ fusion of DQ -> MatMul -> Add is lost
to MatMulAddFusion (the linear runs as float Gemm after dequantizing), static W4A8 QDQ is never
fused, and MatMulIntegerToFloat is fast only with *unsigned* int8 activations (U8S8; signed S8S8
runs 4-10x slower than fp32). So each QDQ linear becomes one explicit contrib op:

  A8/A4, per-channel weight:  x_q = QuantizeLinear(x, s_x, 128 as uint8)        (= int8 q + 128)
                              [x_q = Clip(x_q, 120, 135)                        A4 only]
                              y = MatMulIntegerToFloat(x_q, W_q, s_x, s_w, 128, -, b)
                              int4 weights are stored as INT4 and widened by a Cast that ORT
                              constant-folds at load: 4-bit on disk, int8 kernel at run time.
  A8, blocked weight:         y = MatMulNBits(x, W_packed, s_w, bias=b, accuracy_level=4)
                              (activations re-quantized to int8 per block at run time)
  weight-only (A16):          y = MatMulNBits(x, W_packed, s_w, bias=b, accuracy_level=4)
                              a per-channel scale is repeated over K blocks, which is exact.
  A8/A4, INT4 weight,         y = MatMulNBits(DequantizeLinear(QuantizeLinear(x)), W_packed, s_w,
  --prefer memory:                            bias=b, accuracy_level=4)
                              the static activation grid kept as QDQ, the weights 4-bit in memory
                              (the int8 path holds them as int8: 1 byte a weight).

Which of those forms a linear takes (`--cpu`, qvla_compiler/core/kernel_choice.py): `generic` (the
default) and `--prefer memory` keep the rule above; another class looks each linear up in its
shipped table of measured ratios by (M, K, N, weight bits), M its rows per call (static shapes, else
rows per sample in the float run over the buffer at batch 1, else unknown: the rule above), and
may choose, from the candidates of its scheme,
  matmul_nbits on a per-channel A8/A4 linear:  the --prefer memory form above (INT8 or INT4 weights)
  float (static A8/A4 only):   y = MatMul(DequantizeLinear(QuantizeLinear(x)), W_float) (+ b), W_float
                               = DequantizeLinear(W_q, s_w) stored (the QDQ model's numbers)
Weight-only linears never go float (their bytes are the point), nor float16 ones (the tables time
float32). A choice changes the kernel only: which linears are quantized and their codes stay.

MatMulNBits always runs at accuracy level 4 (int8 compute, its input re-quantized per K block at
run time), which is what ORT itself makes of a weight-only DequantizeLinear -> MatMul (its
`session.qdq_matmulnbits_accuracy_level` defaults to 4; tested): the `qdq` form's numbers in ORT.
At blocks of 128, level 0 (float compute) ran 8-bit weights 7.2x / 2.5x the float32 linear's time
and 4-bit 0.95x / 1.13x, level 4 0.44x / 1.50x (8-bit) and 0.25x / 1.03x (4-bit), for pi0.5's
conditioning GEMV (1x1024x3072) / a q projection over its chunk (50x1024x2048), 1 thread, x86
without VNNI/AMX-INT8 (bench/results/kernels_pi05_shapes.md).

Every rule is written as match / check (returns the reason it does not apply) / rewrite; a linear
no rule applies to stays QDQ and the census reports it as not on an integer kernel.

float16 and bfloat16 models (qvla_compiler.core.float_types). ORT 1.32's CPU kernels:
MatMulIntegerToFloat is float32 only (a float16 one gets ORT-inserted Casts), MatMulNBits and
QuantizeLinear run float16 natively (the latter slowly), nothing arithmetic runs bfloat16. So:
  float16:   x32 = Cast(x, to=FLOAT)                               (one per input, shared)
             y = Cast(MatMulIntegerToFloat(QuantizeLinear(x32, s_x, 128), W_q, s_x, s_w, 128, -, b),
                      to=FLOAT16)                 MatMulNBits the same way, between the same Casts
             with s_x, s_w, b stored as float32 copies (exact: float16 values). Measured
             (bench/fp16_kernel_casts.py, 1 thread, 4 shapes): W8A8 1.00-1.09x the float32
             linear's time, where ORT's own float16 QuantizeLinear (or the Casts ORT inserts by
             itself around a float16 MatMulIntegerToFloat) took 1.17-2.25x; MatMulNBits 1.02-1.09x.
             MatMulNBits has a float16 kernel (0.96-1.09x), but ORT moves a float16 MatMulNBits
             with float32 neighbours to float32 itself and renames its output, so the census
             could not find it; the Cast form costs at most ~0.1 of its float32 time more.
  bfloat16:  the graph computes in float32 behind a Cast after each bfloat16 graph input and
             before each output (its interface stays bfloat16); then lowered as float32.
The report's dtype entry counts those Casts (`kernel_casts`); the census reads the kernel's own
output (the compile's `Roles.outputs` is pointed past the boundary Cast).
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Mapping

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.kernel_choice import KernelChoice, KernelTable, choose_kernel, load_table
from qvla_compiler.ir.build import add_initializer, remove_dead, trim_optional
from qvla_compiler.ir.results import (CompileInputs, CompilePass, DtypeRecord, LinearRows, LoweringRecord, Observer,
                                      Results, Roles, Selection)
from qvla_compiler.core.float_types import float32_behind_casts, has_float_type, linear_float_type

MS = "com.microsoft"
_ZP_U8 = 128


@dataclasses.dataclass
class QdqLinear:
    matmul: ir.Node
    x: ir.Value  # float input before the activation Q/DQ (the MatMul's A when weight-only)
    act_scale: ir.Value | None
    act_bits: int | None
    weight_q: ir.Value  # INT8 / INT4 initializer (K, N)
    weight_scale: ir.Value
    block: int  # 0 = per output channel
    bias: ir.Value | None
    bias_add: ir.Node | None

    @property
    def output(self) -> ir.Value:
        return (self.bias_add or self.matmul).outputs[0]


def match_qdq_linear(node: ir.Node) -> QdqLinear | None:
    if node.op_type != "MatMul" or node.domain != "":
        return None
    a, b = node.inputs
    wdq = b.producer() if b is not None else None
    if wdq is None or wdq.op_type != "DequantizeLinear" or wdq.inputs[0].const_value is None:
        return None
    block = wdq.attributes.get_int("block_size", 0)
    x, act_scale, act_bits = a, None, None
    adq = a.producer()
    if adq is not None and adq.op_type == "DequantizeLinear":
        q = adq.inputs[0].producer()
        if q is None or q.op_type != "QuantizeLinear":
            return None
        x, act_scale = q.inputs[0], adq.inputs[1]
        act_bits = 4 if _quantized_type(q) == ir.DataType.INT4 else 8
    bias, bias_add = None, None
    users = node.outputs[0].uses()
    if len(users) == 1 and users[0].node.op_type == "Add" and not node.outputs[0].is_graph_output():
        add = users[0].node
        other = add.inputs[1 - users[0].idx]
        if other is not None and other.const_value is not None and len(other.shape or ()) == 1:
            bias, bias_add = other, add
    return QdqLinear(node, x, act_scale, act_bits, wdq.inputs[0], wdq.inputs[1], block, bias, bias_add)


def _quantized_type(q: ir.Node) -> ir.DataType:
    """The integer type a QuantizeLinear produces: its zero point's, else `output_dtype`, else uint8."""
    zp = q.inputs[2] if len(q.inputs) > 2 else None
    if zp is not None and zp.dtype is not None:
        return zp.dtype
    return ir.DataType(q.attributes.get_int("output_dtype", ir.DataType.UINT8))


class LowerOrtCpuPass(ir.passes.InPlacePass):
    """Rewrite every QDQ linear into the kernel chosen for it (see module docstring)."""

    def __init__(self, prefer: str = "speed", kernels: KernelTable | None = None,
                 rows: Mapping[str, int | None] | None = None):
        """`prefer`: "speed" or "memory" (--prefer). `kernels`: the table choosing each linear's form
        (None: the generic rule); `rows`: each linear's rows per call by MatMul node name, where its
        input's shape does not say (absent or None: unknown)."""
        super().__init__()
        self.kernels, self.rows = kernels, dict(rows or {})
        self.choices: dict[str, KernelChoice] = {}  # linear node name -> its form and why
        self.rows_used: dict[str, int | None] = {}  # linear node name -> the M it was chosen for
        self.skipped: dict[str, str] = {}  # linear node name -> reason no rule applied
        # linear node name -> the tensor its integer kernel writes, where that is not the linear's
        # output (a float16 MatMulIntegerToFloat behind its boundary Cast)
        self.kernel_outputs: dict[str, str] = {}
        self.kernel_casts = 0
        self.bfloat16 = False  # computed in float32 behind a bfloat16 interface
        self.prefer_memory = prefer == "memory"

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        graph = model.graph
        self.bfloat16 = bfloat16 = has_float_type(model, ir.DataType.BFLOAT16)
        renamed: dict[str, str] = {}  # graph outputs now written by a boundary Cast: their float32 value inside
        if bfloat16:  # no bfloat16 arithmetic on ORT's CPU provider: float32 inside, bfloat16 interface
            self.kernel_casts += float32_behind_casts(model, ir.DataType.BFLOAT16, renamed)
        shared: dict = {}
        lowered = 0
        for node in list(graph):
            # Matched when reached, not up front: a linear reading an earlier one's output directly
            # (weight-only, no QuantizeLinear between) must see that output's replacement.
            m = match_qdq_linear(node) if node.graph is graph else None
            if m is None:
                continue
            lowered += 1
            reason = check(m)
            if reason:
                self.skipped[m.matmul.name] = reason
                continue
            name, out_name = m.matmul.name, m.output.name
            choice = self.choices[name] = self._choose(m)
            if choice.form == "float":  # the MatMul stays, on the dequantized weight: nothing else moves
                _rewrite_float(graph, m, shared)
                continue
            if out_name in renamed.values():  # its graph output is the boundary Cast's: the census reads this one
                self.kernel_outputs[name] = out_name
            if choice.form == "matmul_nbits" and m.act_bits is not None and m.block == 0:
                # the activation Q/DQ stays: MatMulNBits reads its dequantized (static-grid) values
                new_out = _rewrite_nbits(graph, dataclasses.replace(m, x=m.matmul.inputs[0], act_bits=None), shared)
            elif choice.form == "matmul_nbits":
                new_out = _rewrite_nbits(graph, m, shared)
            else:  # matmul_integer_to_float, int4_cast
                new_out = _rewrite_integer_to_float(graph, m, shared)
            old = m.output
            new_out.type, new_out.shape = old.type, old.shape
            old.replace_all_uses_with(new_out, replace_graph_outputs=True)
            dead = [m.matmul.inputs[0], m.matmul.inputs[1]]
            for n in (m.bias_add, m.matmul):
                if n is not None:
                    graph.remove(n, safe=True)
            old.name, new_out.name = None, out_name
            kernel = new_out.producer()
            if kernel.op_type == "Cast":  # the float16 boundary: the census reads the kernel's own output
                self.kernel_casts += 1
                kernel = kernel.inputs[0].producer()
                kernel.outputs[0].name = f"{out_name}/float32"
                self.kernel_outputs[name] = kernel.outputs[0].name
                kernel.outputs[0].shape = old.shape
            kernel.name = name
            for v in dead:
                remove_dead(graph, v)
        self.kernel_casts += sum(k[0] == "f32 input" for k in shared)
        if any(n.domain == MS for n in graph):
            model.opset_imports.setdefault(MS, 1)
        return ir.passes.PassResult(model, modified=bool(lowered) or bfloat16)

    def _choose(self, m: QdqLinear) -> KernelChoice:
        """The form of one linear: the generic rule without a table and with --prefer memory (INT4
        weights of A8/A4 linears then on MatMulNBits), else the table's at the linear's rows."""
        k, n = m.weight_q.shape
        bits = 4 if m.weight_q.dtype == ir.DataType.INT4 else 8
        static = m.act_bits is not None and m.block == 0
        if self.prefer_memory and static and bits == 4:
            return KernelChoice("matmul_nbits", "--prefer memory: MatMulNBits keeps the INT4 weights 4-bit, on the "
                                "static activation grid")
        rows = self.rows_used[m.matmul.name] = static_rows(m.x) or self.rows.get(m.matmul.name)
        table = self.kernels if self.kernels is not None and not self.prefer_memory else load_table("generic")
        float32 = linear_float_type(m.matmul) == ir.DataType.FLOAT
        exclude = () if m.act_bits is not None and float32 else ("float",)
        choice = choose_kernel(rows, k, n, bits, m.act_bits, table, blocked=m.block > 0, exclude=exclude)
        if self.prefer_memory and self.kernels is not None:
            reason = f"--prefer memory: {choice.form}, the generic rule (the {self.kernels.name} table is not read)"
            return KernelChoice(choice.form, reason)
        if m.act_bits is not None and not float32 and table.isa != "generic":
            return KernelChoice(choice.form, f"{choice.reason} (float not a candidate: the tables time float32)")
        return choice


def static_rows(x: ir.Value) -> int | None:
    """M of one call of a linear reading `x` (..., K): the product of its leading dimensions when
    every one is a number (None otherwise)."""
    shape = x.shape
    if shape is None or len(shape) == 0 or not all(isinstance(d, int) for d in shape[:-1]):
        return None
    return int(np.prod([int(d) for d in shape[:-1]], dtype=np.int64))


class LinearRowsObserver(Observer):
    """Rows per sample of every weight-quantized linear in the float run over the buffer: the
    rows of its input (all but the last axis) over the run's samples (axis 0 of a graph input,
    the buffer's batch axis). A linear whose rows are not a multiple of the samples in some run
    (it does not scale with the batch) or differ between runs gets None: its kernel stays the
    generic rule's. The deployment batch is 1 (a robot calls the policy once per action chunk)."""

    reads = (Selection,)
    writes = (LinearRows,)

    def start(self, model: ir.Model, results: Results) -> list[str]:
        self.inputs = {l.node.name: l.input.name for l in results[Selection].weight_quantized}
        self.batch_input = next(iter(results.buffer.arrays), None)
        self.seen: dict[str, set] = defaultdict(set)
        return list(dict.fromkeys([*self.inputs.values(), *([self.batch_input] if self.batch_input else [])]))

    def update(self, values) -> None:
        samples = values[self.batch_input].shape[0] if self.batch_input in values else 0
        for node, name in self.inputs.items():
            v = values.get(name)
            rows = v.size // v.shape[-1] if v is not None and v.ndim and v.shape[-1] else 0
            self.seen[node].add(rows // samples if samples and rows and rows % samples == 0 else None)

    def finish(self, results: Results) -> None:
        results.put(LinearRows({node: next(iter(s)) if len(s) == 1 else None for node, s in self.seen.items()}))


def kernel_table(config: QuantConfig) -> KernelTable | None:
    """The table --cpu names (None: generic, the rule of the module docstring)."""
    return None if config.cpu == "generic" else load_table(config.cpu)


def reads_rows(config: QuantConfig) -> bool:
    """Whether the lowering looks linears up in a measured table, so it needs their rows."""
    table = kernel_table(config)
    return config.target == "ort-cpu" and config.prefer != "memory" and table is not None and table.isa != "generic"


class LowerOrtCpu(CompilePass):
    """On a compile: the lowering with --prefer; the census's output tensor of each linear moves to
    its kernel's own output where a boundary Cast follows it, the Casts go to the report's `dtype`,
    the linears left in QDQ form (and why) to `LoweringRecord`."""

    reads = (CompileInputs, Roles)
    optional = (DtypeRecord, LinearRows)
    writes = (Roles, DtypeRecord, LoweringRecord)

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        config, rows = self.results.config, self.results.get(LinearRows)
        lowering = LowerOrtCpuPass(config.prefer, kernel_table(config), rows.rows if rows is not None else None)
        result = lowering(model)
        outputs = self.results[Roles].outputs
        outputs.update({k: v for k, v in lowering.kernel_outputs.items() if k in outputs})
        record = self.results.setdefault(DtypeRecord({"dtype": {"model": "float32", "scales": "float32"}}))
        record.entries["dtype"]["kernel_casts"] = lowering.kernel_casts
        if lowering.bfloat16:
            record.entries["dtype"]["compute"] = "float32"
        self.results.put(LoweringRecord(lowering.skipped, lowering.choices, lowering.rows_used))
        return result


def check(m: QdqLinear) -> str | None:
    k, n = m.weight_q.shape
    if m.act_bits == 4 and m.block:
        return "A4 with blocked weights has no ORT CPU integer kernel"
    if m.act_bits is not None and m.block == 0 and m.act_scale.const_value is None:
        return "activation scale is not a constant"
    if (m.act_bits is None or m.block) and k < 16:
        return f"K={k} is below MatMulNBits' smallest block (16)"
    return None


def _rewrite_float(graph: ir.Graph, m: QdqLinear, shared: dict) -> None:
    """The weight's DequantizeLinear replaced by its values, stored in its float type (computed as
    ONNX's DequantizeLinear does: q * s_w, per output channel or per block of K); the activation
    Q/DQ, the MatMul and the bias Add stay, so ORT runs a float MatMul on the QDQ model's numbers."""
    wkey = ("float", m.weight_q.name, m.weight_scale.name, m.block)
    if wkey not in shared:  # unrolled steps sharing a weight share its float copy
        q = m.weight_q.const_value.numpy().astype(np.float32)
        scale = m.weight_scale.const_value.numpy()
        rows = np.repeat(scale, m.block, axis=0)[: q.shape[0]] if m.block else scale[None, :]
        w = (q * rows.astype(np.float32)).astype(scale.dtype)
        shared[wkey] = add_initializer(graph, f"{m.matmul.name}_w_float", w)
    old = m.matmul.inputs[1]
    m.matmul.replace_input_with(1, shared[wkey])
    remove_dead(graph, old)


def _rewrite_integer_to_float(graph: ir.Graph, m: QdqLinear, shared: dict) -> ir.Value:
    """`shared` caches what several linears can read once: the uint8 zero point, one quantized
    activation per (input, scale) (q/k/v reading one norm output), one int8 widening per INT4
    weight (steps sharing a weight: one constant-folded copy in ORT, not one per step), one
    float32 Cast per float16 input and one float32 copy per float16 constant."""
    base = m.matmul.name
    nodes = []
    if "zp" not in shared:
        shared["zp"] = add_initializer(graph, "qvla_act_zp_u8", np.array(_ZP_U8, np.uint8))
    zp = shared["zp"]
    boundary = _Float32Boundary(graph, m, shared, nodes)
    akey = ("x", m.x.name, m.act_scale.name, m.act_bits)
    if akey not in shared:
        q = ir.node("QuantizeLinear", [boundary.input(), boundary.constant(m.act_scale), zp], name=f"{base}_quant")
        nodes.append(q)
        xq = q.outputs[0]
        if m.act_bits == 4:  # int8 QuantizeLinear saturates at +-127; A4 must saturate at [-8, 7]
            lo = add_initializer(graph, f"{base}_a4_lo", np.array(_ZP_U8 - 8, np.uint8))
            hi = add_initializer(graph, f"{base}_a4_hi", np.array(_ZP_U8 + 7, np.uint8))
            nodes.append(ir.node("Clip", [xq, lo, hi], name=f"{base}_a4_clip"))
            xq = nodes[-1].outputs[0]
        shared[akey] = xq
    w = m.weight_q
    if w.dtype == ir.DataType.INT4:
        wkey = ("w", w.name)
        if wkey not in shared:
            cast = ir.node("Cast", [w], {"to": ir.DataType.INT8}, name=f"{base}_w_int8")
            nodes.insert(0, cast)
            shared[wkey] = cast.outputs[0]
        w = shared[wkey]
    inputs = [shared[akey], w, boundary.constant(m.act_scale), boundary.constant(m.weight_scale), zp, None,
              boundary.constant(m.bias)]
    mm = ir.node("MatMulIntegerToFloat", trim_optional(inputs), domain=MS)
    nodes.append(mm)
    out = boundary.output(mm.outputs[0])
    graph.insert_before(m.matmul, nodes)
    return out


class _Float32Boundary:
    """ORT's CPU integer kernels run float32 (MatMulIntegerToFloat only has a float32 kernel, and
    ORT's float16 QuantizeLinear made the linear 1.17-2.2x slower than a Cast plus the float32 one:
    bench/fp16_kernel_casts.py). For a linear computing in another float type the kernel reads
    Cast(x, to=FLOAT) (one per input, shared) and float32 copies of its float constants, and a
    Cast back to the linear's type follows; for a float32 linear everything is as it was."""

    def __init__(self, graph: ir.Graph, m: QdqLinear, shared: dict, nodes: list):
        self.graph, self.m, self.shared, self.nodes = graph, m, shared, nodes
        self.ftype = linear_float_type(m.matmul)
        self.active = self.ftype != ir.DataType.FLOAT

    def input(self) -> ir.Value:
        x = self.m.x
        if not self.active:
            return x
        key = ("f32 input", x.name)
        if key not in self.shared:
            cast = ir.node("Cast", [x], {"to": ir.DataType.FLOAT}, name=f"{x.name}_to_float32")
            cast.outputs[0].name, cast.outputs[0].dtype = f"{x.name}/float32", ir.DataType.FLOAT
            self.nodes.append(cast)
            self.shared[key] = cast.outputs[0]
        return self.shared[key]

    def constant(self, value: ir.Value | None) -> ir.Value | None:
        if not self.active or value is None or value.dtype == ir.DataType.FLOAT:
            return value
        key = ("f32", value.name)
        if key not in self.shared:
            self.shared[key] = add_initializer(self.graph, f"{value.name}_float32",
                                               value.const_value.numpy().astype(np.float32))
        return self.shared[key]

    def output(self, y: ir.Value) -> ir.Value:
        if not self.active:
            return y
        y.dtype = ir.DataType.FLOAT
        back = ir.node("Cast", [y], {"to": self.ftype}, name=f"{self.m.matmul.name}_to_{self.ftype.name.lower()}")
        self.nodes.append(back)
        return back.outputs[0]


def _rewrite_nbits(graph: ir.Graph, m: QdqLinear, shared: dict) -> ir.Value:
    k, n = m.weight_q.shape
    bits = 4 if m.weight_q.dtype == ir.DataType.INT4 else 8
    block = m.block or _nbits_block(k)
    wkey = ("nbits", m.weight_q.name, m.weight_scale.name, block)
    if wkey not in shared:  # unrolled steps sharing a weight share its packed copy
        shared[wkey] = _pack_nbits(graph, m, bits, block)
    packed, scales = shared[wkey]
    attrs = {"K": k, "N": n, "bits": bits, "block_size": block, "accuracy_level": 4}  # see the module docstring
    nodes = []
    boundary = _Float32Boundary(graph, m, shared, nodes)
    mm = ir.node("MatMulNBits", trim_optional([boundary.input(), packed, scales, None, None, boundary.constant(m.bias)]),
                 attrs, domain=MS)
    nodes.append(mm)
    out = boundary.output(mm.outputs[0])
    graph.insert_before(m.matmul, nodes)
    return out


def _pack_nbits(graph: ir.Graph, m: QdqLinear, bits: int, block: int) -> tuple[ir.Value, ir.Value]:
    """MatMulNBits' B (N, blocks, block*bits/8 codes, zero point 2^(bits-1)) and scales (N, blocks)."""
    q = m.weight_q.const_value.numpy().astype(np.int16)  # (K, N)
    k, n = q.shape
    scale = m.weight_scale.const_value.numpy().astype(np.float32)
    blocks = -(-k // block)
    if m.block == 0:
        scale = np.repeat(scale[None, :], blocks, axis=0)  # per-channel == same scale in every block
    codes = np.full((blocks * block, n), 2 ** (bits - 1), np.int16)  # padding code = zero point = 0.0
    codes[:k] = q + 2 ** (bits - 1)
    codes = codes.T.reshape(n, blocks, block).astype(np.uint8)
    if bits == 4:
        codes = codes[..., 0::2] | (codes[..., 1::2] << 4)
    base = m.matmul.name
    packed = add_initializer(graph, f"{base}_nbits", np.ascontiguousarray(codes))
    return packed, add_initializer(graph, f"{base}_nbits_scale", np.ascontiguousarray(scale.T))  # float32 values


def _nbits_block(k: int) -> int:
    """Largest power-of-two block in [16, 128] not longer than K (fewest scales, no waste)."""
    block = 16
    while block * 2 <= min(k, 128):
        block *= 2
    return block
