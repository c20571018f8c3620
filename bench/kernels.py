"""Which ONNX Runtime CPU kernel should a quantized linear lower to? Measure, don't guess.

For each shape (rows M, K, N) one linear y = x @ W + b is built in every candidate form and timed
interleaved in one process (round-robin, so machine load hits every variant alike); the median of
`--reps` calls is reported as a ratio to fp32, with the max relative error vs the fp32 output.

    python bench/kernels.py [--threads 1 2] [--reps 50] [--shapes M,K,N ...] [--out bench/results/kernels.json]

Its one-linear builders (fp32_linear, integer_to_float_linear, nbits_linear, qdq_float_linear) also
build the forms bench/kernel_table.py times for qvla_compiler/core/kernel_choice.py.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto as T
from onnx import helper as h
from onnx import numpy_helper as nh

from qvla_compiler.core.config import u8s8_saturates

# the last two are pi0.5's action expert at real size: an adaRMS conditioning GEMV (one row per step)
# and a q projection over the 50-step chunk
SHAPES = [(32, 256, 256), (160, 256, 1024), (160, 1024, 256), (32, 2048, 2048), (1, 1024, 3072), (50, 1024, 2048)]


def linear_model(nodes, inits, k, n, opset=17) -> onnx.ModelProto:
    """One linear x (M, K) -> y (M, N) from `nodes`, M dynamic."""
    graph = h.make_graph(nodes, "linear", [h.make_tensor_value_info("x", T.FLOAT, ["M", k])],
                         [h.make_tensor_value_info("y", T.FLOAT, ["M", n])], inits)
    return h.make_model(graph, opset_imports=[h.make_opsetid("", opset), h.make_opsetid("com.microsoft", 1)])


def const(name, arr):
    return nh.from_array(np.asarray(arr), name)


def int4_tensor(name: str, q: np.ndarray) -> onnx.TensorProto:
    """An INT4 initializer of int codes in [-8, 7], packed two a byte (the first in the low nibble)."""
    flat = (np.asarray(q, np.int8).reshape(-1) & 0x0F).astype(np.uint8)
    if flat.size % 2:
        flat = np.append(flat, np.uint8(0))
    return h.make_tensor(name, T.INT4, list(q.shape), (flat[0::2] | (flat[1::2] << 4)).tobytes(), raw=True)


def per_channel(w: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric per-output-channel int codes (K, N) on the full +-(2^(bits-1) - 1) grid and their scales."""
    qmax = 2 ** (bits - 1) - 1
    s = (np.abs(w).max(0) / qmax).astype(np.float32)
    return np.clip(np.round(w / s), -qmax - 1, qmax).astype(np.int8), s


def fp32_linear(w: np.ndarray, b: np.ndarray) -> onnx.ModelProto:
    k, n = w.shape
    return linear_model([h.make_node("MatMul", ["x", "W"], ["t"]), h.make_node("Add", ["t", "b"], ["y"])],
                        [const("W", w), const("b", b)], k, n)


def _act_qdq(sx: float, zx: int, dequantize: bool) -> tuple[list, list]:
    """x -> xq (QuantizeLinear; uint8 at zero point 128, int8 at 0) [-> xd (DequantizeLinear)]."""
    inits = [const("sx", np.float32(sx)), const("zx", (np.uint8 if zx else np.int8)(zx))]
    nodes = [h.make_node("QuantizeLinear", ["x", "sx", "zx"], ["xq"])]
    if dequantize:
        nodes.append(h.make_node("DequantizeLinear", ["xq", "sx", "zx"], ["xd"]))
    return nodes, inits


def integer_to_float_linear(wq, sw, b, sx: float, zx: int, int4: bool = False) -> onnx.ModelProto:
    """QuantizeLinear -> com.microsoft MatMulIntegerToFloat; `int4`: the codes stored as INT4 and
    widened by a Cast ORT folds at load (passes/lower_ort_cpu.py's W4A8 form, opset 21)."""
    k, n = wq.shape
    nodes, inits = _act_qdq(sx, zx, dequantize=False)
    inits += [const("sw", sw), const("b", b)]
    if int4:
        inits.append(int4_tensor("W4", wq))
        nodes.append(h.make_node("Cast", ["W4"], ["Wq"], to=T.INT8))
    else:
        inits.append(const("Wq", wq))
    nodes.append(h.make_node("MatMulIntegerToFloat", ["xq", "Wq", "sx", "sw", "zx", "", "b"], ["y"], domain="com.microsoft"))
    return linear_model(nodes, inits, k, n, 21 if int4 else 17)


def nbits_linear(w, b, bits: int, block: int, accuracy_level: int, act_qdq: float | None = None) -> onnx.ModelProto:
    """com.microsoft MatMulNBits on symmetric `block`-wise codes of w (zero point 2^(bits-1));
    `act_qdq` = s_x: it reads QuantizeLinear -> DequantizeLinear(x) (uint8, zero point 128)."""
    k, n = w.shape
    qmax, zp = 2 ** (bits - 1) - 1, 2 ** (bits - 1)
    wb = w.T.reshape(n, k // block, block)
    s = (np.abs(wb).max(-1) / qmax).astype(np.float32)
    q = np.clip(np.round(wb / s[..., None]), -zp, qmax).astype(np.int16) + zp
    packed = (q[..., 0::2] | (q[..., 1::2] << 4)) if bits == 4 else q
    nodes, inits = _act_qdq(act_qdq, 128, dequantize=True) if act_qdq is not None else ([], [])
    nodes.append(h.make_node("MatMulNBits", ["xd" if nodes else "x", "B", "S", "", "", "b"], ["y"], domain="com.microsoft",
                             K=k, N=n, bits=bits, block_size=block, accuracy_level=accuracy_level))
    return linear_model(nodes, inits + [const("B", packed.astype(np.uint8)), const("S", s), const("b", b)], k, n)


def qdq_float_linear(w, b, sx: float) -> onnx.ModelProto:
    """QuantizeLinear -> DequantizeLinear(x) -> float MatMul + Add: a static-A8 linear kept float."""
    k, n = w.shape
    nodes, inits = _act_qdq(sx, 128, dequantize=True)
    nodes += [h.make_node("MatMul", ["xd", "W"], ["t"]), h.make_node("Add", ["t", "b"], ["y"])]
    return linear_model(nodes, inits + [const("W", w), const("b", b)], k, n)


def variants(w: np.ndarray, b: np.ndarray, sx: float) -> dict[str, onnx.ModelProto]:
    k, n = w.shape
    w8, sw8 = per_channel(w, 8)
    w4, sw4 = per_channel(w, 4)
    out = {"fp32 MatMul+Add": fp32_linear(w, b),
           "W8A8 MatMulIntegerToFloat S8S8": integer_to_float_linear(w8, sw8, b, sx, 0),
           "W8A8 MatMulIntegerToFloat U8S8": integer_to_float_linear(w8, sw8, b, sx, 128),
           "W4A8 INT4->Cast->MatMulIntegerToFloat U8S8": integer_to_float_linear(w4, sw4, b, sx, 128, int4=True)}
    # MatMulNBits, symmetric blocks: 4-bit (the blocked / weight-only W4 paths) and 8-bit
    # (--kept-float-weights int8), at accuracy level 0 (float compute) and 4 (int8 compute)
    for bits in (4, 8):
        for bs in (32, 128):
            if k % bs:
                continue
            for acc in (0, 4):
                out[f"W{bits} MatMulNBits block {bs} accuracy_level {acc}"] = nbits_linear(w, b, bits, bs, acc)
    # the weight-only QDQ form (what `--target qdq` emits): ORT turns it into MatMulNBits at accuracy
    # level 4 itself (its session.qdq_matmulnbits_accuracy_level), so these rows time that kernel
    nodes = [h.make_node("DequantizeLinear", ["Wq", "sw"], ["Wd"], axis=1), h.make_node("MatMul", ["x", "Wd"], ["t"]),
             h.make_node("Add", ["t", "b"], ["y"])]
    out["W8 weight-only DequantizeLinear->MatMul+Add"] = linear_model(nodes, [const("Wq", w8), const("sw", sw8), const("b", b)], k, n)
    out["W4 weight-only INT4 DequantizeLinear->MatMul+Add"] = linear_model(
        nodes, [int4_tensor("Wq", w4), const("sw", sw4), const("b", b)], k, n, 21)
    # the canonical static W4A8 QDQ that ORT does not fuse
    s = (np.abs(w.reshape(k // 32, 32, n)).max(1) / 7).astype(np.float32)
    q = np.clip(np.round(w / np.repeat(s, 32, 0)), -8, 7).astype(np.int8)
    a_nodes, a_inits = _act_qdq(sx, 0, dequantize=True)
    nodes = [*a_nodes, h.make_node("DequantizeLinear", ["Wq", "sw"], ["Wd"], axis=0, block_size=32),
             h.make_node("MatMul", ["xd", "Wd"], ["t"]), h.make_node("Add", ["t", "b"], ["y"])]
    out["W4A8 static QDQ (ORT fusion)"] = linear_model(
        nodes, [int4_tensor("Wq", q), const("sw", s), *a_inits, const("b", b)], k, n, 21)
    a_nodes, a_inits = _act_qdq(sx, 128, dequantize=True)
    nodes = [*a_nodes, h.make_node("DequantizeLinear", ["Wq", "sw"], ["Wd"], axis=1), h.make_node("MatMul", ["xd", "Wd"], ["t"]),
             h.make_node("Add", ["t", "b"], ["y"])]
    out["W8A8 static QDQ MatMul+Add (ORT fusion)"] = linear_model(nodes, [const("Wq", w8), const("sw", sw8), *a_inits, const("b", b)], k, n)
    return out


def measure(shape, threads: int, reps: int, seed: int = 0) -> list[dict]:
    m, k, n = shape
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((m, k)).astype(np.float32)
    w = (rng.standard_normal((k, n)) / np.sqrt(k)).astype(np.float32)
    b = rng.standard_normal(n).astype(np.float32)
    ref = x @ w + b
    sessions = {}
    for name, model in variants(w, b, float(np.abs(x).max() / 127)).items():
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        sessions[name] = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    times = {name: [] for name in sessions}
    errors = {name: float(np.abs(s.run(None, {"x": x})[0] - ref).max() / np.abs(ref).max()) for name, s in sessions.items()}
    for _ in range(3):
        for s in sessions.values():
            s.run(None, {"x": x})
    for _ in range(reps):
        for name, s in sessions.items():
            t = time.perf_counter()
            s.run(None, {"x": x})
            times[name].append(time.perf_counter() - t)
    base = float(np.median(times["fp32 MatMul+Add"]))
    return [{"M": m, "K": k, "N": n, "threads": threads, "variant": name, "median_us": round(float(np.median(t)) * 1e6, 1),
             "ratio_to_fp32": round(float(np.median(t)) / base, 3), "max_rel_err": round(errors[name], 5)} for name, t in times.items()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--shapes", nargs="+", default=None, metavar="M,K,N",
                   help="linears to time (K a multiple of 32); default " + " ".join(",".join(map(str, s)) for s in SHAPES))
    p.add_argument("--out", default="bench/results/kernels.json")
    args = p.parse_args(argv)
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    shapes = [tuple(int(v) for v in x.split(",")) for x in args.shapes] if args.shapes else SHAPES
    rows = [r for t in args.threads for shape in shapes for r in measure(shape, t, args.reps)]
    # the U8S8 timings depend on whether the CPU has an int8 dot product (VNNI / AMX-INT8)
    cpu = "x86 without VNNI/AMX-INT8" if u8s8_saturates() else "VNNI, AMX-INT8 or not x86"
    result = {"command": command, "onnxruntime": ort.__version__, "machine": platform.processor() or platform.machine(),
              "int8_dot_product": cpu, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    lines = [f"Command: `{command}` (onnxruntime {ort.__version__}; CPU: {cpu})", "",
             "| M x K x N | threads | variant | median us | x fp32 | max rel err |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['M']}x{r['K']}x{r['N']} | {r['threads']} | {r['variant']} | {r['median_us']} | {r['ratio_to_fp32']} | {r['max_rel_err']} |" for r in rows]
    Path(args.out).with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
