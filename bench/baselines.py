"""What a user would run instead of qvla, and the model-file accounting every benchmark row shares.

Baselines (ONNX Runtime's own tools, with the settings its documentation shows):
- `ort_quantize_static`: `quant_pre_process`, then `quantize_static` in QDQ format, per-channel
  int8 weights, int8 activations (MinMax calibration on the same buffer qvla uses), every MatMul.
- `ort_int4_weight_only`: `MatMulNBitsQuantizer` (int4, symmetric, block 128, accuracy_level 4,
  every MatMul with a constant weight) -> com.microsoft MatMulNBits.

    python bench/baselines.py static FP32.onnx --calib BUFFER.npz -o OUT.onnx
    python bench/baselines.py int4 FP32.onnx -o OUT.onnx

Accounting (`weight_accounting`), read from the ONNX file only (dims and types, never the data):
a *quantized weight* is an integer initializer that is the weight of an integer linear kernel
(MatMulIntegerToFloat / MatMulInteger / QLinearMatMul B, possibly through a Cast from INT4;
MatMulNBits B; or a DequantizeLinear of a rank-2 integer initializer feeding a MatMul/Gemm).
For each one, deduplicated by initializer name (unrolled denoising steps share one weight):
    fp32 bytes      = 4 K N  (+ 4 N for its bias)
    quantized bytes = integer weight (INT4 = 0.5 byte) + scales + zero points (+ the float bias)
The whole model is the sum of every initializer and Constant-node tensor as stored.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quant_pre_process, quantize_static
from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

from qvla_compiler.core.atomic import atomic_path
from qvla_compiler.census import INTEGER_KERNELS

INT4_TYPES = {TensorProto.INT4, TensorProto.UINT4}
INTEGER_TYPES = {TensorProto.INT8, TensorProto.UINT8, TensorProto.INT4, TensorProto.UINT4, TensorProto.INT16,
                 TensorProto.UINT16, TensorProto.INT32}
ORT_INT4_SETTINGS = {"bits": 4, "block_size": 128, "is_symmetric": True, "accuracy_level": 4,
                     "op_types_to_quantize": ("MatMul",)}
ORT_STATIC_SETTINGS = {"quant_format": "QDQ", "per_channel": True, "op_types_to_quantize": ["MatMul"],
                       "activation_type": "QInt8", "weight_type": "QInt8", "calibrate_method": "MinMax"}


# ------------------------------------------------------------------------------------------------
# baselines


class BufferReader:
    """onnxruntime CalibrationDataReader over a qvla calibration buffer (.npz), one sample per call."""

    def __init__(self, buffer_path: str | os.PathLike, input_names: list[str]):
        with np.load(buffer_path) as data:
            missing = [n for n in input_names if n not in data]
            if missing:
                raise ValueError(f"{buffer_path} lacks model input(s) {missing}")
            self.arrays = {n: data[n] for n in input_names}
        self.count = len(next(iter(self.arrays.values())))
        self.index = 0

    def get_next(self):
        if self.index >= self.count:
            return None
        i, self.index = self.index, self.index + 1
        return {n: a[i:i + 1] for n, a in self.arrays.items()}

    def rewind(self):
        self.index = 0

    def __iter__(self):  # ORT's GPTQ (matmul_nbits_quantizer) iterates the reader instead of calling get_next
        self.rewind()
        while (feed := self.get_next()) is not None:
            yield feed


def ort_quantize_static(fp32: str | os.PathLike, buffer: str | os.PathLike, out: str | os.PathLike) -> dict:
    """ORT's static QDQ W8A8 of every MatMul; returns the settings used."""
    with tempfile.TemporaryDirectory(prefix="bench-ort-static-") as work, atomic_path(out) as tmp:
        pre = Path(work) / "preprocessed.onnx"
        quant_pre_process(str(fp32), str(pre))
        names = [i.name for i in onnx.load(str(pre), load_external_data=False).graph.input]
        quantize_static(str(pre), str(tmp), BufferReader(buffer, names),
                        quant_format=QuantFormat.QDQ, per_channel=True, op_types_to_quantize=["MatMul"],
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
    return dict(ORT_STATIC_SETTINGS)


def ort_int4_weight_only(fp32: str | os.PathLike, out: str | os.PathLike) -> dict:
    """ORT's int4 weight-only quantizer (MatMulNBits); returns the settings used."""
    logging.getLogger("onnxruntime.quantization.matmul_nbits_quantizer").setLevel(logging.WARNING)
    s = ORT_INT4_SETTINGS
    quantizer = MatMulNBitsQuantizer(onnx.load(str(fp32)), bits=s["bits"], block_size=s["block_size"],
                                     is_symmetric=s["is_symmetric"], accuracy_level=s["accuracy_level"],
                                     op_types_to_quantize=s["op_types_to_quantize"])
    quantizer.process()
    with atomic_path(out) as tmp:
        quantizer.model.save_model_to_file(str(tmp), use_external_data_format=False)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in ORT_INT4_SETTINGS.items()}


# ------------------------------------------------------------------------------------------------
# accounting


def tensor_bytes(t: onnx.TensorProto) -> float:
    n = int(np.prod(t.dims)) if len(t.dims) else 1
    if t.data_type in INT4_TYPES:
        return n / 2
    if t.data_type == TensorProto.STRING:
        return float(sum(len(s) for s in t.string_data))
    return n * onnx.helper.tensor_dtype_to_np_dtype(t.data_type).itemsize


def _constants(graph: onnx.GraphProto) -> dict[str, onnx.TensorProto]:
    out = {t.name: t for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant" and node.domain in ("", "ai.onnx"):
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.TENSOR:
                    out[node.output[0]] = attr.t
    return out


def model_weight_bytes(graph: onnx.GraphProto) -> float:
    """Bytes of every initializer and Constant-node tensor as stored (INT4 = 0.5 byte)."""
    return float(sum(tensor_bytes(t) for t in _constants(graph).values()))


def _float_bias(graph, consumers, constants, value: str, n: int) -> onnx.TensorProto | None:
    """The 1-D float constant of size N added right after ``value`` (a MatMul's output), if any."""
    for node in consumers.get(value, []):
        if node.op_type == "Add":
            other = [i for i in node.input if i != value]
            t = constants.get(other[0]) if other else None
            if t is not None and t.data_type == TensorProto.FLOAT and int(np.prod(t.dims)) == n:
                return t
    return None


def quantized_weights(model: onnx.ModelProto) -> dict[str, dict]:
    """Every quantized linear weight in the file -> {K, N, fp32_bytes, quantized_bytes, kernel}."""
    graph = model.graph
    constants = _constants(graph)
    producer = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list] = {}
    for node in graph.node:
        for i in node.input:
            consumers.setdefault(i, []).append(node)

    def const(name):
        return constants.get(name) if name else None

    def through_cast(name):
        """An integer constant, directly or behind one Cast (INT4 storage widened for the kernel)."""
        t = const(name)
        if t is None and name in producer and producer[name].op_type == "Cast":
            return through_cast(producer[name].input[0])
        return (name, t) if t is not None and t.data_type in INTEGER_TYPES else (None, None)

    found = {}

    def add(key, w, k, n, parts, bias, kernel):
        if key in found:
            return
        q = tensor_bytes(w) + sum(tensor_bytes(p) for p in parts if p is not None)
        q += tensor_bytes(bias) if bias is not None else 0
        found[key] = {"K": int(k), "N": int(n), "kernel": kernel, "bias": bias is not None,
                      "fp32_bytes": 4 * k * n + (4 * n if bias is not None else 0), "quantized_bytes": q}

    for node in graph.node:
        ins = list(node.input) + [""] * 8
        if node.op_type in ("MatMulIntegerToFloat", "MatMulInteger", "QLinearMatMul"):
            b_index, scale_index, zp_index = {"MatMulIntegerToFloat": (1, 3, 5), "MatMulInteger": (1, None, 3),
                                              "QLinearMatMul": (3, 4, 5)}[node.op_type]
            key, w = through_cast(ins[b_index])
            if w is None or len(w.dims) != 2:
                continue
            bias = const(ins[6]) if node.op_type == "MatMulIntegerToFloat" else None
            parts = [const(ins[scale_index]) if scale_index else None, const(ins[zp_index])]
            add(key, w, w.dims[0], w.dims[1], parts, bias, node.op_type)
        elif node.op_type == "MatMulNBits":
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
            w = const(ins[1])
            if w is None:
                continue
            parts = [const(ins[2]), const(ins[3]), const(ins[4])]
            add(ins[1], w, attrs["K"], attrs["N"], parts, const(ins[5]), "MatMulNBits")
        elif node.op_type == "DequantizeLinear":
            w = const(ins[0])
            if w is None or w.data_type not in INTEGER_TYPES or len(w.dims) != 2:
                continue
            users = [u for u in consumers.get(node.output[0], []) if u.op_type in ("MatMul", "Gemm")]
            if not users:
                continue
            k, n = w.dims
            if users[0].op_type == "Gemm" and any(a.name == "transB" and a.i for a in users[0].attribute):
                n, k = w.dims
            bias = const(users[0].input[2]) if users[0].op_type == "Gemm" and len(users[0].input) > 2 else \
                _float_bias(graph, consumers, constants, users[0].output[0], n)
            add(ins[0], w, k, n, [const(ins[1]), const(ins[2])], bias, "DequantizeLinear")
    return found


def weight_accounting(path: str | os.PathLike) -> dict:
    """Bytes of the quantized weights (vs their fp32/fp16 size) and of the whole model file."""
    model = onnx.load(str(path), load_external_data=False)
    weights = quantized_weights(model)
    fp32 = sum(w["fp32_bytes"] for w in weights.values())
    quant = sum(w["quantized_bytes"] for w in weights.values())
    whole = model_weight_bytes(model.graph)
    return {
        "quantized_weights": len(weights),
        "quantized_kernels": dict(Counter(w["kernel"] for w in weights.values())),
        "quantized_parts_fp32_bytes": fp32,
        "quantized_parts_fp32_weight_bytes": sum(4 * w["K"] * w["N"] for w in weights.values()),
        "quantized_parts_bytes": quant,
        "quantized_parts_vs_fp32": quant / fp32 if fp32 else None,
        "quantized_parts_vs_fp16": 2 * quant / fp32 if fp32 else None,
        "model_bytes": whole,
        "file_bytes": Path(path).stat().st_size,
    }


def ort_kernel_census(path: str | os.PathLike) -> dict:
    """From ORT's own optimized graph: how many of the file's quantized weights feed an integer kernel."""
    file_weights = len(quantized_weights(onnx.load(str(path), load_external_data=False)))
    with tempfile.TemporaryDirectory(prefix="bench-census-") as tmp:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.optimized_model_filepath = os.path.join(tmp, "optimized.onnx")
        # past 2 GB the optimized dump only serializes with its weights outside the proto
        opts.add_session_config_entry("session.optimized_model_external_initializers_file_name", "optimized.onnx.data")
        ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        optimized = onnx.load(opts.optimized_model_filepath, load_external_data=False)
    constants = _constants(optimized.graph)
    weight_index = {"MatMulIntegerToFloat": 1, "MatMulInteger": 1, "QLinearMatMul": 3, "MatMulNBits": 1,
                    "DynamicQuantizeMatMul": 1, "QGemm": 3}
    on_integer = {n.input[weight_index[n.op_type]] for n in optimized.graph.node
                  if n.op_type in INTEGER_KERNELS and len(n.input) > weight_index[n.op_type]
                  and n.input[weight_index[n.op_type]] in constants}
    ops = Counter(n.op_type for n in optimized.graph.node)
    return {"quantized_weights": file_weights, "weights_on_integer_kernel": len(on_integer),
            "ort_ops": {k: ops[k] for k in sorted(ops) if k in INTEGER_KERNELS | {"MatMul", "Gemm", "FusedMatMul",
                                                                               "DequantizeLinear", "QuantizeLinear"}}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="ONNX Runtime's own quantizers on a float ONNX policy.")
    p.add_argument("method", choices=("static", "int4"), help="static: quantize_static W8A8 QDQ; int4: MatMulNBits")
    p.add_argument("model", help="float ONNX model")
    p.add_argument("--calib", help="calibration buffer (.npz keyed by input name); required for static")
    p.add_argument("-o", "--output", required=True)
    args = p.parse_args(argv)
    if args.method == "static" and not args.calib:
        p.error("static needs --calib")
    settings = (ort_quantize_static(args.model, args.calib, args.output) if args.method == "static"
                else ort_int4_weight_only(args.model, args.output))
    print(json.dumps({"settings": settings, **weight_accounting(args.output)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
