"""Output error of the compiled policy vs float, per reparameterization and calibration option.

For each option set, `qvla-compile` the float model with the calibration buffer and measure the
relative error of the action chunk, mean|y - y_float| / mean|y_float|, on a *held-out* buffer
recorded from rollouts with other seeds (so the calibration data is not also the test data).

    python bench/reparam_ablation.py --model build/vla.onnx --calib build/calib.npz \
        --heldout build/heldout.npz [--bits w4a8 w8a8] [--out bench/results/reparam_ablation.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from qvla_compiler import cli
from qvla_compiler.atomic import write_text_atomic

OPTIONS = {
    "none": ["--smooth", "0", "--no-rotate", "--no-atm", "--no-ohb"],
    "smooth": ["--no-rotate", "--no-atm", "--no-ohb"],
    "rotate-heads": ["--smooth", "0", "--no-atm", "--no-ohb"],
    "rotate-residual": ["--smooth", "0", "--no-rotate", "--rotate-residual", "--no-atm", "--no-ohb"],
    "smooth+rotate-heads (default reparam.)": ["--no-atm", "--no-ohb"],
    "smooth+rotate-heads, held-out choice per O": ["--rotate-heldout", "--no-atm", "--no-ohb"],
    "default reparam. + residual": ["--rotate-residual", "--no-atm", "--no-ohb"],
    "default (+ATM+OHB)": [],
    "default + per-step scales": ["--per-step-scales"],
}


def rel_error(model: str, reference: np.ndarray, feeds: dict) -> float:
    y = ort.InferenceSession(model, providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    return float(np.abs(y - reference).mean() / np.abs(reference).mean())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True)
    p.add_argument("--calib", required=True)
    p.add_argument("--heldout", required=True)
    p.add_argument("--bits", nargs="+", default=["w4a8", "w8a8"])
    p.add_argument("--out", default="bench/results/reparam_ablation.json")
    args = p.parse_args(argv)
    command = "python bench/reparam_ablation.py " + " ".join(sys.argv[1:] if argv is None else argv)
    feeds = dict(np.load(args.heldout))
    reference = ort.InferenceSession(args.model, providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for bits in args.bits:
            for name, opts in OPTIONS.items():
                out = str(Path(tmp) / "m.onnx")
                t = time.perf_counter()
                code = cli.main([args.model, "--calib", args.calib, "-o", out, "--bits", bits, *opts])
                seconds = time.perf_counter() - t
                err = rel_error(out, reference, feeds) if code == 0 else None
                rows.append({"bits": bits, "options": name, "flags": " ".join(opts), "rel_error": err,
                             "compile_seconds": round(seconds, 1)})
                print(f"{bits:6} {name:40} {err if err is None else round(err, 5)}", flush=True)
    write_text_atomic(args.out, json.dumps({"command": command, "heldout_samples": int(reference.shape[0]), "rows": rows}, indent=1))
    lines = [f"Command: `{command}`", "", "| bits | options | flags | rel. action error (held-out) |", "|---|---|---|---|"]
    def cell(err):
        return "failed" if err is None else f"{err:.4f}"

    lines += [f"| {r['bits']} | {r['options']} | `{r['flags']}` | {cell(r['rel_error'])} |" for r in rows]
    write_text_atomic(Path(args.out).with_suffix(".md"), "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
