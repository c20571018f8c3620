"""NNCF's int8 post-training quantization of the export: OpenVINO's own tool as a baseline
(the optional extra `.[openvino]`; bench/openvino_peer.py times it beside qvla's outputs).

ORT's `quant_pre_process` runs first: its constant folding removes the Gemms that read only
constants (the unrolled steps' time embeddings), on which NNCF's bias correction fails (an
assertion in its ONNX backend). Then `nncf.quantize` (model_type TRANSFORMER, every sample of the
buffer qvla calibrates on) -> QDQ int8 weights and activations. `--io-float` puts the linears
qvla's roles call `other` (state / action / time projections, adaLN conditioning, the vision
projection) into NNCF's ignored scope, as qvla's layout keeps them float.

    python -m bench.nncf_baseline FP32.onnx --calib BUFFER.npz -o OUT.onnx [--io-float]   # from the repo root

Kept apart from bench/baselines.py, whose bytes key the benchmark's compiled results.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
from pathlib import Path

import onnx
from onnxruntime.quantization import quant_pre_process

from bench.baselines import BufferReader, weight_accounting
from qvla_compiler import analyze, load_model
from qvla_compiler.core.atomic import atomic_path

_BIG = 2**31 - 2**26  # protobuf's 2 GB limit, with room for the graph itself


def nncf_int8(fp32: str | os.PathLike, buffer: str | os.PathLike, out: str | os.PathLike, io_float: bool = False,
              pre_processed: str | os.PathLike | None = None) -> dict:
    """Writes NNCF's int8 model of `fp32` to `out`; returns the settings used (module docstring).
    `pre_processed`: quant_pre_process's output of `fp32`, made already (bench/real_latency.py
    shares one between its baselines); a model past protobuf's 2 GB is written with external data."""
    import nncf  # optional: nncf (the openvino extra)

    nncf.set_log_level(logging.WARNING)
    ignored = sorted(l.node.name for l in analyze(load_model(fp32)) if l.role == "other") if io_float else []
    with tempfile.TemporaryDirectory(prefix="bench-nncf-") as work, atomic_path(out) as tmp:
        pre = Path(pre_processed) if pre_processed else Path(work) / "preprocessed.onnx"
        if not pre_processed:
            quant_pre_process(str(fp32), str(pre))
        model = onnx.load(str(pre))
        reader = BufferReader(buffer, [i.name for i in model.graph.input])
        quantized = nncf.quantize(model, nncf.Dataset(reader), subset_size=reader.count,
                                  model_type=nncf.ModelType.TRANSFORMER,
                                  ignored_scope=nncf.IgnoredScope(names=ignored, validate=False))
        big = sum(len(t.raw_data) for t in quantized.graph.initializer) > _BIG
        onnx.save(quantized, str(tmp), save_as_external_data=big, all_tensors_to_one_file=True,
                  location=f"{Path(out).name}.data" if big else None)
    return {"nncf": nncf.__version__, "preprocess": "onnxruntime.quantization.quant_pre_process",
            "model_type": "TRANSFORMER", "subset_size": reader.count, "ignored_scope": ignored,
            "other": "nncf.quantize defaults (preset MIXED for transformers, fast bias correction)"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="NNCF int8 PTQ of a float ONNX policy.")
    p.add_argument("model", help="float ONNX model")
    p.add_argument("--calib", required=True, help="calibration buffer (.npz keyed by input name)")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--io-float", action="store_true", help="keep the linears of role `other` float")
    p.add_argument("--pre-processed", help="quant_pre_process's output of MODEL, made already")
    args = p.parse_args(argv)
    settings = nncf_int8(args.model, args.calib, args.output, args.io_float, args.pre_processed)
    print(json.dumps({"settings": settings, **weight_accounting(args.output)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
