"""Where the error of a compiled real graph comes from (issue: pi0/SmolVLA vs pi0.5 at random weights).

Run after `python -m bench.real_graphs` has left its graphs in --workdir:

    python -m bench.real_graphs.sensitivity [--workdir /tmp/qvla-real-graphs] [--graphs pi0-reduced-denoise,...]

For each graph (the float ONNX and its 8-sample calibration buffer), compiled with the Python API at
--target qdq and run in ONNX Runtime on the buffer's samples (relative L2 of the output vs the float
graph's; "on calib", like real_graphs.md's column of that name):
- W8A8 / W4A8 with the percentile clip (the default) and `--act-clip mse`, W4A8 with GPTQ weights as
  well, and the weight-only W8A16 / W4A16 (RTN, GPTQ): how much of the error is the activations',
  how much the weights';
- `down float`: W8A8 with every MLP down projection kept float (their input is gelu(g) * u, the
  heavy-tailed product);
- `own SQNR`: each quantized linear's own rounding SQNR (--layer-error), averaged per projection kind;
- `1% weight noise`: the output error when every linear qvla quantizes gets float Gaussian noise of
  1% of its column RMS instead of rounding: the network's own amplification of weight error, with
  no quantizer involved. Equal noise, different output error = the network, not the compiler.
Results: bench/results/real_graphs_sensitivity.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import onnx_ir as ir

from qvla_compiler.compiler import compile_model
from qvla_compiler.core.calib_buffer import load_calibration_buffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.model_io import load_model
from qvla_compiler.core.probes import make_session
from qvla_compiler.ir.results import Roles, Selection
from qvla_compiler.pipeline import analyze, compile_inputs

REPO = Path(__file__).resolve().parents[2]
GRAPHS = ("pi0-reduced-denoise", "pi05-reduced-denoise", "smolvla-reduced-denoise")
ROWS = {  # label -> QuantConfig fields (target qdq)
    "w8a8": {"bits": "w8a8"}, "w8a8 mse": {"bits": "w8a8", "act_clip": "mse"},
    "w4a8": {"bits": "w4a8"}, "w4a8 mse": {"bits": "w4a8", "act_clip": "mse"},
    "w4a8 gptq mse": {"bits": "w4a8", "act_clip": "mse", "weights": "gptq"},
    "w8a16": {"bits": "w8a16"}, "w4a16": {"bits": "w4a16"}, "w4a16 gptq": {"bits": "w4a16", "weights": "gptq"},
}


def _session_outputs(model, feeds: dict) -> np.ndarray:
    return make_session(model).run(None, feeds)[0]


def _rel(y: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(y - ref) / np.linalg.norm(ref))


def _kind(name: str) -> str:
    for k in ("gate_proj", "up_proj", "down_proj", "fc1", "fc2"):
        if k in name:
            return k
    return name.rsplit(".", 1)[-1]


def measure_graph(onnx_path: Path, calib_path: Path) -> dict:
    buf = load_calibration_buffer(calib_path, load_model(onnx_path))
    feeds = buf.arrays
    ref = _session_outputs(load_model(onnx_path), feeds)
    entry: dict = {"samples": buf.num_samples, "rows": {}}
    for label, fields in ROWS.items():
        result = compile_model(load_model(onnx_path), buf, QuantConfig(target="qdq", **fields))
        entry["rows"][label] = _rel(_session_outputs(result.model, feeds), ref)
    probe = compile_model(load_model(onnx_path), buf, QuantConfig(bits="w8a8", target="qdq", layer_error=True))
    quantized = [l for l in probe.report["layers"] if l["quantized"]]
    sqnr = defaultdict(list)
    for l in quantized:
        if l.get("local_sqnr_db") is not None:
            sqnr[_kind(l["name"])].append(l["local_sqnr_db"])
    entry["own_sqnr_db_w8a8"] = {k: round(float(np.mean(v)), 1) for k, v in sorted(sqnr.items())}
    downs = tuple(sorted({l["weight"] for l in quantized if _kind(l["name"]) in ("down_proj", "fc2")}))
    kept = compile_model(load_model(onnx_path), buf, QuantConfig(bits="w8a8", target="qdq", kept_float=downs))
    entry["rows"]["w8a8 down float"] = _rel(_session_outputs(kept.model, feeds), ref)
    entry["weight_noise_1pct"] = _weight_noise_error(onnx_path, feeds, ref)
    entry["quantized_linears"] = len(quantized)
    return entry


def _weight_noise_error(onnx_path: Path, feeds: dict, ref: np.ndarray) -> float:
    """The layout's linears found as a compile finds them (constants lifted, shared copies merged),
    each weight perturbed once by 1% of its output channel's RMS."""
    model = load_model(onnx_path)
    config = QuantConfig(bits="w8a16")  # weight-only: the roles need no buffer
    results = analyze(model, compile_inputs(None, config))
    rng = np.random.default_rng(0)
    done = set()
    for layer in Selection.of(results[Roles], results.config).selected:
        if layer.weight_key in done:
            continue
        done.add(layer.weight_key)
        w = layer.weight.const_value.numpy().astype(np.float32)
        rms = np.sqrt((w * w).mean(axis=1 if layer.transposed else 0, keepdims=True))  # per output channel
        layer.weight.const_value = ir.tensor((w + 0.01 * rms * rng.standard_normal(w.shape)).astype(np.float32))
    return _rel(_session_outputs(model, feeds), ref)


def render(results: dict) -> str:
    cols = [*ROWS, "w8a8 down float"]
    lines = ["# Where the real graphs' quantization error comes from", "",
             "Written by `python -m bench.real_graphs.sensitivity` (method in bench/real_graphs/sensitivity.py) on the "
             "graphs `python -m bench.real_graphs` exported (random weights). Output relative L2 vs the float graph on "
             "its 8 calibration samples, `--target qdq` run in ONNX Runtime.", "",
             "| graph | " + " | ".join(cols) + " | 1% weight noise | own SQNR dB (W8A8) |",
             "|---" * (len(cols) + 3) + "|"]
    for name, e in results["graphs"].items():
        sq = ", ".join(f"{k} {v}" for k, v in e["own_sqnr_db_w8a8"].items())
        lines.append(f"| {name} | " + " | ".join(f"{e['rows'][c]:.4f}" for c in cols)
                     + f" | {e['weight_noise_1pct']:.4f} | {sq} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.real_graphs.sensitivity", description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "qvla-real-graphs")
    p.add_argument("--graphs", default=",".join(GRAPHS))
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "real_graphs_sensitivity")
    args = p.parse_args(argv)
    results = {"command": "python -m bench.real_graphs.sensitivity " + " ".join(argv if argv is not None else sys.argv[1:]),
               "machine": platform.machine(), "graphs": {}}
    for name in args.graphs.split(","):
        onnx_path, calib = args.workdir / f"{name}.onnx", args.workdir / f"{name}.calib.npz"
        if not onnx_path.exists() or not calib.exists():
            print(f"sensitivity: {onnx_path} or its buffer is missing: run python -m bench.real_graphs first; skipped")
            continue
        results["graphs"][name] = measure_graph(onnx_path, calib)
        print(name, json.dumps(results["graphs"][name]), flush=True)
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(render(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
