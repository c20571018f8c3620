"""What does a float16 model pay for ORT's float32-only integer kernel? Measure, don't guess.

One linear y = x @ W + b (x: M x K) is built in float32 and in float16 and compiled by the
compiler's own passes (InsertQdqPass, LowerOrtCpuPass), so each form is what qvla emits:

    W8A8     QuantizeLinear + MatMulIntegerToFloat (float32-only kernel)
    W4A16    MatMulNBits, accuracy_level 4 (level 0 before ff10998: its results were measured so)
    W4A8/32  MatMulNBits, blocks of 32, accuracy_level 4

For float16, "qvla" is what the lowering emits: Cast(x, float32), the float32 kernel (float32
copies of scales and bias), Cast back to float16. Compared with: W8A8 with its QuantizeLinear
reading the float16 x (ORT's float16 QuantizeLinear kernel), and with the kernel also given
float16 scales/bias/output (ORT then inserts the Casts itself); MatMulNBits with its own float16
kernel (float16 A, scales, bias).

Variants are timed interleaved in one process (round-robin, so machine load hits all alike); the
median of `--reps` calls is reported in microseconds, with the max relative error of each float16
form vs its float32 form on the same input.

    python bench/fp16_kernel_casts.py [--threads 1 2] [--reps 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from qvla_compiler.core.quant_math import quantize_weight
from qvla_compiler.core.float_types import convert_float_type
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.passes.insert_qdq import InsertQdqPass, LinearQuantPlan
from qvla_compiler.passes.lower_ort_cpu import LowerOrtCpuPass

SHAPES = [(32, 256, 256), (160, 256, 1024), (160, 1024, 256), (32, 2048, 2048)]
F16 = ir.DataType.FLOAT16


def linear(m: int, k: int, n: int, dtype: ir.DataType, bits: int, act_bits: int | None, block: int, seed: int = 0):
    """x @ W + b in `dtype`, quantized and lowered by the compiler's passes when `bits`. The weight
    is rounded once on float16-representable scales, so every form of a scheme has the same
    integers and scales and differs only in the float type around the kernel."""
    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((k, n)) / np.sqrt(k)).astype(np.float32)
    b = (rng.standard_normal(n) * 0.1).astype(np.float16).astype(np.float32)
    x = ir.Value(name="x", shape=ir.Shape(["M", k]), type=ir.TensorType(ir.DataType.FLOAT))
    graph = ir.Graph([x], [], nodes=[], opset_imports={"": 21}, name="linear")
    wv = ir.Value(name="W", shape=ir.Shape([k, n]), type=ir.TensorType(ir.DataType.FLOAT), const_value=ir.tensor(w, name="W"))
    bv = ir.Value(name="b", shape=ir.Shape([n]), type=ir.TensorType(ir.DataType.FLOAT), const_value=ir.tensor(b, name="b"))
    graph.register_initializer(wv)
    graph.register_initializer(bv)
    mm = ir.node("MatMul", [x, wv], name="mm")
    add = ir.node("Add", [mm.outputs[0], bv], name="add")
    graph.extend([mm, add])
    add.outputs[0].name = "y"
    add.outputs[0].dtype, add.outputs[0].shape = ir.DataType.FLOAT, ir.Shape(["M", n])
    graph.outputs.append(add.outputs[0])
    model = ir.Model(graph, ir_version=10)
    if dtype != ir.DataType.FLOAT:
        convert_float_type(model, ir.DataType.FLOAT, dtype)
    layer = LinearLayer(mm, wv, None, False, bv, add, "mlp", "llm", None, "mm", k, n)
    if bits:
        qw = quantize_weight(w, bits, block, scale_dtype=np.float16)
        InsertQdqPass([LinearQuantPlan(layer, qw, 0.05 if act_bits else None, act_bits)])(model)
        LowerOrtCpuPass()(model)
    return model


def _f16(graph: ir.Graph, v: ir.Value) -> ir.Value:
    if v.dtype == F16:
        return v
    if f"{v.name}_f16" in graph.initializers:
        return graph.initializers[f"{v.name}_f16"]
    f16 = ir.Value(name=f"{v.name}_f16", shape=v.shape, type=ir.TensorType(F16),
                   const_value=ir.tensor(v.const_value.numpy().astype(np.float16)))
    graph.register_initializer(f16)
    return f16


def native_float16(model: ir.Model, kernel_too: bool) -> ir.Model:
    """Undo qvla's float32 boundary of the one linear: its QuantizeLinear (W8A8) reads the float16
    x with a float16 scale; `kernel_too`: the kernel also takes float16 scales and bias and
    writes float16 (MatMulNBits' own float16 kernel; for MatMulIntegerToFloat, which has none,
    ORT inserts the Casts itself)."""
    graph = model.graph
    to_f32 = next(n for n in graph if n.op_type == "Cast" and n.inputs[0].name == "x")
    kernel = next(n for n in graph if n.domain == "com.microsoft")
    for use in list(to_f32.outputs[0].uses()):
        use.node.replace_input_with(use.idx, to_f32.inputs[0])
        if use.node.op_type == "QuantizeLinear":
            use.node.replace_input_with(1, _f16(graph, use.node.inputs[1]))
    graph.remove(to_f32, safe=True)
    if kernel_too:
        scale_inputs = (2, 3, 6) if kernel.op_type == "MatMulIntegerToFloat" else (2, 5)
        for i in scale_inputs:
            if i < len(kernel.inputs) and kernel.inputs[i] is not None:
                kernel.replace_input_with(i, _f16(graph, kernel.inputs[i]))
        back = kernel.outputs[0].uses()[0].node
        kernel.outputs[0].dtype = F16
        back.outputs[0].replace_all_uses_with(kernel.outputs[0], replace_graph_outputs=True)
        graph.remove(back, safe=True)
        kernel.outputs[0].name = "y"
    return model


def forms(m: int, k: int, n: int) -> dict[str, tuple[ir.Model, str | None]]:
    """name -> (model, the float32 form it is compared with)."""
    out = {}
    for label, bits, act, block in [("fp", 0, None, 0), ("W8A8", 8, 8, 0), ("W4A16", 4, None, 0), ("W4A8/32", 4, 8, 32)]:
        out[f"{label} f32"] = (linear(m, k, n, ir.DataType.FLOAT, bits, act, block), None)
        out[f"{label} f16 qvla"] = (linear(m, k, n, F16, bits, act, block), f"{label} f32")
        if label == "W8A8":
            out[f"{label} f16 float16 QuantizeLinear"] = (native_float16(linear(m, k, n, F16, bits, act, block), False), f"{label} f32")
            out[f"{label} f16 ORT-inserted Casts"] = (native_float16(linear(m, k, n, F16, bits, act, block), True), f"{label} f32")
        elif bits:
            out[f"{label} f16 native kernel"] = (native_float16(linear(m, k, n, F16, bits, act, block), True), f"{label} f32")
    return out


def session(model: ir.Model, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    return ort.InferenceSession(ir.serde.serialize_model(model).SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--reps", type=int, default=200)
    args = p.parse_args()
    print(f"onnxruntime {ort.__version__}; median us per call over {args.reps} interleaved calls "
          "(1 thread: CPU time of the calling thread, which ORT runs a 1-thread session on, so other load on "
          "the machine does not count; more threads: wall time)")
    for threads in args.threads:
        for m, k, n in SHAPES:
            x = np.random.default_rng(1).standard_normal((m, k)).astype(np.float32)
            built = forms(m, k, n)
            sessions = {name: session(model, threads) for name, (model, _) in built.items()}
            feeds = {name: {"x": x if name.endswith("f32") else x.astype(np.float16)} for name in built}
            outs = {name: s.run(None, feeds[name])[0].astype(np.float32) for name, s in sessions.items()}
            times = {name: [] for name in sessions}
            clock = time.thread_time if threads == 1 else time.perf_counter
            for _ in range(args.reps):
                for name, s in sessions.items():
                    t = clock()
                    s.run(None, feeds[name])
                    times[name].append(clock() - t)
            print(f"\nthreads={threads}  M={m} K={k} N={n}")
            for name, (_, ref) in built.items():
                us = 1e6 * float(np.median(times[name]))
                line = f"  {name:24s} {us:9.1f} us"
                if ref is not None:
                    r = outs[ref]
                    err = float(np.abs(outs[name] - r).max() / max(np.abs(r).max(), 1e-12))
                    line += f"   {us / (1e6 * float(np.median(times[ref]))):5.2f}x its f32 form, max rel. err {err:.1e}"
                print(line)


if __name__ == "__main__":
    main()
