"""Run-time memory of a model in ONNX Runtime (or OpenVINO's CPU plugin): each model in a fresh process, resident set size
before the session, after creating it and after a call (Linux /proc/self/status VmRSS; the peak is
VmHWM), with the file's bytes.

    python bench/memory.py MODEL.onnx [MODEL.onnx ...] [--feeds FEEDS.npz] [--threads 1]
                           [--runtime onnxruntime|openvino] [--out bench/results/memory]

Without --out the table is only printed (an ad-hoc run never overwrites a committed result).

Why a fresh process per model: ORT keeps arenas and mapped weights for the life of a process, so
successive sessions in one process measure each other. `session MB` = RSS after the session is
created minus before (the weights ORT holds, as it holds them: an INT4 weight behind a Cast to INT8
is held as INT8, 1 byte a weight; MatMulNBits keeps 4 bits); `call MB` = the growth from one call
(activations, arena). Records the CPU's int8 features with the numbers.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime  # noqa: F401  (the library's own pages are in before the first RSS reading)

from qvla_compiler.runtime.latency import cpu_int8_features, model_runner
from qvla_compiler.runtime.policy import import_openvino


def _rss_mb(field: str = "VmRSS") -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"{field} not in /proc/self/status")


def file_bytes(path) -> int:
    """A model's bytes on disk: the .onnx and its external data file, if any."""
    path = Path(path)
    return path.stat().st_size + sum(p.stat().st_size for p in path.parent.glob(path.name + ".data"))


def measure_here(model: str, feeds: str | None, threads: int, runtime: str = "onnxruntime") -> dict:
    """In this process: RSS around session creation (an ORT session, or OpenVINO's compiled model)
    and one call."""
    if runtime == "openvino":  # the library, its ONNX reader and CPU plugin loaded first: not the model's
        import_openvino().Core().get_property("CPU", "FULL_DEVICE_NAME")
        from openvino.frontend import FrontEndManager  # optional: openvino (the handoff/openvino extras)

        FrontEndManager().load_by_framework("onnx")
    before = _rss_mb()
    call = model_runner(Path(model), threads, runtime)  # feed -> first output (the model's own inputs)
    created = _rss_mb()
    if feeds:
        with np.load(feeds) as data:
            call({k: data[k][:1] for k in data.files})
    called = _rss_mb()
    return {"rss_before_mb": round(before, 1), "session_mb": round(created - before, 1),
            "call_mb": round(called - created, 1), "peak_rss_mb": round(_rss_mb("VmHWM"), 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+")
    p.add_argument("--feeds", help="an .npz of model inputs (a calibration buffer); the first sample is fed once")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="write OUT.json and OUT.md (default: print only)")
    p.add_argument("--runtime", choices=("onnxruntime", "openvino"), default="onnxruntime")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:  # one model, this process: print the JSON line
        print(json.dumps(measure_here(args.models[0], args.feeds, args.threads, args.runtime)))
        return 0
    command = shlex.join(["python", "bench/memory.py", *(argv if argv is not None else sys.argv[1:])])
    rows = []
    for model in args.models:
        child = [sys.executable, __file__, model, "--child", "--threads", str(args.threads), "--runtime", args.runtime,
                 *(["--feeds", args.feeds] if args.feeds else [])]
        done = subprocess.run(child, check=True, capture_output=True, text=True)
        row = {"model": model, "file_mb": round(file_bytes(model) / 2**20, 1),
               **json.loads(done.stdout.strip().splitlines()[-1])}
        rows.append(row)
        print(f"{model}: file {row['file_mb']} MB, session {row['session_mb']} MB, call {row['call_mb']} MB, "
              f"peak RSS {row['peak_rss_mb']} MB", flush=True)
    result = {"command": command, "cpu": cpu_int8_features(), "threads": args.threads, "runtime": args.runtime,
              "rows": rows}
    if args.out is None:
        return 0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [f"# Run-time memory in {'OpenVINO' if args.runtime == 'openvino' else 'ONNX Runtime'} (a fresh process per model)", "",
             f"Command: `{command}`; CPU {result['cpu']}; {args.threads} thread(s).", "",
             "| model | file MB | session MB | call MB | peak RSS MB |", "|---|---|---|---|---|"]
    lines += [f"| `{r['model']}` | {r['file_mb']} | {r['session_mb']} | {r['call_mb']} | {r['peak_rss_mb']} |" for r in rows]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
