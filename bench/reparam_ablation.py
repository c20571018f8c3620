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
from qvla_compiler.core.atomic import write_text_atomic
from qvla_compiler.core.config import u8s8_saturates

OPTIONS = {  # head rotation's default depends on the weight bits, so every row but the defaults names it
    "none": ["--smooth", "0", "--no-rotate", "--no-atm", "--no-ohb"],
    "smooth": ["--no-rotate", "--no-atm", "--no-ohb"],
    "rotate-heads": ["--smooth", "0", "--rotate", "--no-atm", "--no-ohb"],
    "rotate-residual": ["--smooth", "0", "--no-rotate", "--rotate-residual", "--no-atm", "--no-ohb"],
    "smooth+rotate-heads": ["--rotate", "--no-atm", "--no-ohb"],
    "smooth+rotate-heads, held-out choice per O": ["--rotate", "--rotate-heldout", "--no-atm", "--no-ohb"],
    "smooth+rotate-heads+residual": ["--rotate", "--rotate-residual", "--no-atm", "--no-ohb"],
    "default reparam. (head rotation for 8-bit weights only)": ["--no-atm", "--no-ohb"],
    "default (+ATM+OHB)": [],
    "default + per-step scales": ["--per-step-scales"],
    # 8-bit weights on the full int8 grid even where the auto default limits them to +-63 (x86
    # without VNNI, where ORT's U8S8 GEMM saturates int16 pair sums); no effect on 4-bit weights
    "default, full-range 8-bit weights": ["--no-reduce-range"],
    "default, 8-bit weights on +-63": ["--reduce-range"],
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
    saturates = u8s8_saturates()  # what the reduce-range default resolved to on this CPU
    write_text_atomic(args.out, json.dumps({"command": command, "heldout_samples": int(reference.shape[0]),
                                            "u8s8_saturates": saturates, "rows": rows}, indent=1))
    default = "on (+-63)" if saturates else "off (+-127)"
    lines = [f"Command: `{command}`", "", f"8-bit weight grid by default on this CPU: reduce-range {default}.", "", "| bits | options | flags | rel. action error (held-out) |", "|---|---|---|---|"]
    def cell(err):
        return "failed" if err is None else f"{err:.4f}"

    lines += [f"| {r['bits']} | {r['options']} | `{r['flags']}` | {cell(r['rel_error'])} |" for r in rows]
    write_text_atomic(Path(args.out).with_suffix(".md"), "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
