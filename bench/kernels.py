"""Which ONNX Runtime CPU kernel should a quantized linear lower to? Measure, don't guess.

For each shape (rows M, K, N) one linear y = x @ W + b is built in every candidate form and timed
interleaved in one process (round-robin, so machine load hits every variant alike); the median of
`--reps` calls is reported as a ratio to fp32, with the max relative error vs the fp32 output.

    python bench/kernels.py [--threads 1 2] [--reps 50] [--shapes M,K,N ...] [--out bench/results/kernels.json]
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


def _model(nodes, inits, k, n, opset=17):
    graph = h.make_graph(nodes, "linear", [h.make_tensor_value_info("x", T.FLOAT, ["M", k])],
                         [h.make_tensor_value_info("y", T.FLOAT, ["M", n])], inits)
    return h.make_model(graph, opset_imports=[h.make_opsetid("", opset), h.make_opsetid("com.microsoft", 1)])


def _c(name, arr):
    return nh.from_array(np.asarray(arr), name)


def variants(w: np.ndarray, b: np.ndarray, sx: float) -> dict[str, onnx.ModelProto]:
    k, n = w.shape
    sw8 = (np.abs(w).max(0) / 127).astype(np.float32)
    w8 = np.clip(np.round(w / sw8), -128, 127).astype(np.int8)
    sw4 = (np.abs(w).max(0) / 7).astype(np.float32)
    w4 = np.clip(np.round(w / sw4), -8, 7).astype(np.int8)
    out = {"fp32 MatMul+Add": _model([h.make_node("MatMul", ["x", "W"], ["t"]), h.make_node("Add", ["t", "b"], ["y"])],
                                     [_c("W", w), _c("b", b)], k, n)}

    def mmitf(name, wq, sw, zx, opset=17, cast=False):
        zdt = np.uint8 if zx else np.int8
        nodes = [h.make_node("QuantizeLinear", ["x", "sx", "zx"], ["xq"])]
        inits = [_c("sx", np.float32(sx)), _c("zx", zdt(zx)), _c("sw", sw), _c("b", b)]
        if cast:
            inits.append(h.make_tensor("W4", T.INT4, list(wq.shape), wq.flatten().tolist()))
            nodes.append(h.make_node("Cast", ["W4"], ["Wq"], to=T.INT8))
        else:
            inits.append(_c("Wq", wq))
        nodes.append(h.make_node("MatMulIntegerToFloat", ["xq", "Wq", "sx", "sw", "zx", "", "b"], ["y"], domain="com.microsoft"))
        out[name] = _model(nodes, inits, k, n, opset)

    mmitf("W8A8 MatMulIntegerToFloat S8S8", w8, sw8, 0)
    mmitf("W8A8 MatMulIntegerToFloat U8S8", w8, sw8, 128)
    mmitf("W4A8 INT4->Cast->MatMulIntegerToFloat U8S8", w4, sw4, 128, opset=21, cast=True)
    # MatMulNBits, symmetric blocks: 4-bit (the blocked / weight-only W4 paths) and 8-bit
    # (--kept-float-weights int8), at accuracy level 0 (float compute) and 4 (int8 compute)
    for bits in (4, 8):
        qmax, zp = 2 ** (bits - 1) - 1, 2 ** (bits - 1)
        for bs in (32, 128):
            if k % bs:
                continue
            wb = w.T.reshape(n, k // bs, bs)
            s = (np.abs(wb).max(-1) / qmax).astype(np.float32)
            q = np.clip(np.round(wb / s[..., None]), -zp, qmax).astype(np.int16) + zp
            packed = (q[..., 0::2] | (q[..., 1::2] << 4)) if bits == 4 else q
            for acc in (0, 4):
                node = h.make_node("MatMulNBits", ["x", "B", "S", "", "", "b"], ["y"], domain="com.microsoft",
                                   K=k, N=n, bits=bits, block_size=bs, accuracy_level=acc)
                out[f"W{bits} MatMulNBits block {bs} accuracy_level {acc}"] = _model(
                    [node], [_c("B", packed.astype(np.uint8)), _c("S", s), _c("b", b)], k, n)
    # the weight-only QDQ form (what `--target qdq` emits): ORT turns it into MatMulNBits at accuracy
    # level 4 itself (its session.qdq_matmulnbits_accuracy_level), so these rows time that kernel
    nodes = [h.make_node("DequantizeLinear", ["Wq", "sw"], ["Wd"], axis=1), h.make_node("MatMul", ["x", "Wd"], ["t"]),
             h.make_node("Add", ["t", "b"], ["y"])]
    out["W8 weight-only DequantizeLinear->MatMul+Add"] = _model(nodes, [_c("Wq", w8), _c("sw", sw8), _c("b", b)], k, n)
    out["W4 weight-only INT4 DequantizeLinear->MatMul+Add"] = _model(
        nodes, [h.make_tensor("Wq", T.INT4, [k, n], w4.flatten().tolist()), _c("sw", sw4), _c("b", b)], k, n, 21)
    # the canonical static W4A8 QDQ that ORT does not fuse
    s = (np.abs(w.reshape(k // 32, 32, n)).max(1) / 7).astype(np.float32)
    q = np.clip(np.round(w / np.repeat(s, 32, 0)), -8, 7).astype(np.int8)
    nodes = [h.make_node("QuantizeLinear", ["x", "sx", "zx"], ["xq"]), h.make_node("DequantizeLinear", ["xq", "sx", "zx"], ["xd"]),
             h.make_node("DequantizeLinear", ["Wq", "sw"], ["Wd"], axis=0, block_size=32),
             h.make_node("MatMul", ["xd", "Wd"], ["t"]), h.make_node("Add", ["t", "b"], ["y"])]
    out["W4A8 static QDQ (ORT fusion)"] = _model(nodes, [h.make_tensor("Wq", T.INT4, [k, n], q.flatten().tolist()), _c("sw", s),
                                                        _c("sx", np.float32(sx)), _c("zx", np.int8(0)), _c("b", b)], k, n, 21)
    nodes = [h.make_node("QuantizeLinear", ["x", "sx", "zx"], ["xq"]), h.make_node("DequantizeLinear", ["xq", "sx", "zx"], ["xd"]),
             h.make_node("DequantizeLinear", ["Wq", "sw"], ["Wd"], axis=1), h.make_node("MatMul", ["xd", "Wd"], ["t"]),
             h.make_node("Add", ["t", "b"], ["y"])]
    out["W8A8 static QDQ MatMul+Add (ORT fusion)"] = _model(nodes, [_c("Wq", w8), _c("sw", sw8), _c("sx", np.float32(sx)),
                                                                   _c("zx", np.uint8(128)), _c("b", b)], k, n)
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
