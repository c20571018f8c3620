"""Compiling with the command line in a subprocess (wall time, peak RSS), and running the result."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

REPO = Path(__file__).resolve().parents[2]


# A child's ru_maxrss includes the RSS of the parent it was forked from (Linux keeps the max across
# exec), so the child reports its own peak instead: VmHWM of its post-exec address space, at exit.
_PEAK_PREFIX = ("import atexit, os, sys\n"
                "def _peak():\n"
                "    line = next(l for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
                "    open(os.environ['QVLA_BENCH_PEAK_FILE'], 'w').write(line.split()[1])\n"
                "atexit.register(_peak)\n")


def run_cli(args: list[str]) -> dict:
    """Run `qvla-compile ARGS` at the lowest priority; wall time and the process's peak RSS."""
    return run_python(_PEAK_PREFIX + "from qvla_compiler.cli import main\nsys.exit(main(sys.argv[1:]))\n", args)


def run_python(code: str, args: list[str]) -> dict:
    with tempfile.TemporaryFile() as out, tempfile.NamedTemporaryFile("r", suffix=".peak") as peak:
        env = dict(os.environ, QVLA_BENCH_PEAK_FILE=peak.name)
        start = time.perf_counter()
        proc = subprocess.run(["nice", "-n", "19", sys.executable, "-c", code, *args], stdout=out,
                              stderr=subprocess.STDOUT, cwd=REPO, env=env)
        seconds = time.perf_counter() - start
        out.seek(0)
        text = out.read().decode(errors="replace")
        kb = peak.read().strip()
    return {"returncode": proc.returncode, "seconds": round(seconds, 1),
            "peak_rss_mb": round(int(kb) / 1024) if kb else None, "output": text}


def ort_session(path: Path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def output_error(reference: np.ndarray, value: np.ndarray) -> dict:
    ref, val = reference.astype(np.float64), value.astype(np.float64)
    return {"rel_l2": float(np.linalg.norm(val - ref) / (np.linalg.norm(ref) + 1e-30)),
            "max_abs": float(np.abs(val - ref).max()), "ref_max_abs": float(np.abs(ref).max())}



def cli_has_option(option: str) -> bool:
    return option in run_cli(["--help"])["output"]


def file_bytes(path: Path) -> int:
    return path.stat().st_size + sum(p.stat().st_size for p in path.parent.glob(path.name + ".data"))


def run_samples(path: Path, samples: list[dict]) -> np.ndarray:
    session = ort_session(path)
    return np.concatenate([session.run(None, x)[0] for x in samples])


def run_api_compile(model: Path, calib: Path, out: Path, bits: str, report: Path, calib_batch: int) -> dict:
    """The CLI's compile through the Python API with a calibration batch size, in a subprocess
    (so its time and peak memory are measured like the CLI's)."""
    code = _PEAK_PREFIX + ("import json\n"
            "from qvla_compiler.core.calib_buffer import load_calibration_buffer\n"
            "from qvla_compiler.compiler import compile_model\n"
            "from qvla_compiler.core.config import QuantConfig\n"
            "from qvla_compiler.core.model_io import load_model, save_model\n"
            "model_path, calib, out, bits, report, batch = sys.argv[1:]\n"
            "model = load_model(model_path)\n"
            "result = compile_model(model, load_calibration_buffer(calib, model), QuantConfig(bits=bits, calib_batch=int(batch)))\n"
            "open(report, 'w').write(json.dumps(result.report, indent=1))\n"
            "sys.exit(3) if result.left_float else save_model(result.model, out)\n")
    return run_python(code, [str(model), str(calib), str(out), bits, str(report), str(calib_batch)])

