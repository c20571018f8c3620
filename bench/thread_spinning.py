"""Why qvla-eval runs its --reference on one thread: ORT's spinning pool threads and sessions called in turn.

    python bench/thread_spinning.py [--model build/bench/qv-w4a8.onnx] [--reference build/bench/fp32.onnx]
                                    [--feeds build/bench/calib.npz] [--calls 40]

After a run, ONNX Runtime's intra-op pool threads spin for a while before they sleep
(`session.intra_op.allow_spinning`, on by default). When two sessions with their own pools are
called in turn, as qvla-eval calls the policy and its reference, one pool still spins while the
other session runs, and on a 2-core machine it takes that session's cores. Measured here: the
median latency of `--model` alone, and of `--model` and `--reference` called in turn, for each
thread count and spinning setting, plus the setting qvla-eval uses (policy at 2 threads with
spinning, reference at 1 thread: a 1-thread session runs on the caller's thread and has no pool).
Writes bench/results/thread_spinning.{json,md}. The feed is sample 0 of the buffer (batch 1).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


def session(path: str, threads: int, spinning: bool) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def median_ms(sessions: list[ort.InferenceSession], feed: dict, calls: int) -> float:
    """Median latency of sessions[0] when every session in the list is called in turn."""
    feeds = [{i.name: feed[i.name] for i in s.get_inputs()} for s in sessions]
    times = []
    for n in range(calls + 3):  # 3 warm-up rounds
        for k, (s, f) in enumerate(zip(sessions, feeds)):
            start = time.perf_counter()
            s.run(None, f)
            if k == 0 and n >= 3:
                times.append(time.perf_counter() - start)
    return round(float(np.median(times)) * 1e3, 2)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="build/bench/qv-w4a8.onnx")
    p.add_argument("--reference", default="build/bench/fp32.onnx")
    p.add_argument("--feeds", default="build/bench/calib.npz")
    p.add_argument("--calls", type=int, default=40)
    p.add_argument("--out", default="bench/results/thread_spinning.json")
    args = p.parse_args(argv)
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    with np.load(args.feeds) as data:
        feed = {k: data[k][:1] for k in data.files}
    rows = []
    for threads, ref_threads, spinning in [(1, 1, True), (2, 2, True), (2, 2, False), (2, 1, True)]:
        model = session(args.model, threads, spinning)
        reference = session(args.reference, ref_threads, spinning)
        rows.append({"threads": threads, "reference_threads": ref_threads, "spinning": spinning,
                     "alone_ms": median_ms([model], feed, args.calls),
                     "in_turn_with_reference_ms": median_ms([model, reference], feed, args.calls)})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": command, "onnxruntime": ort.__version__, "model": args.model,
                               "reference": args.reference, "calls": args.calls, "rows": rows}, indent=1))
    lines = [f"Command: `{command}` (onnxruntime {ort.__version__}); median ms per call of {args.model}", "",
             "| threads | reference threads | spinning | alone | in turn with the reference |", "|---|---|---|---|---|"]
    lines += [f"| {r['threads']} | {r['reference_threads']} | {'on' if r['spinning'] else 'off'} | {r['alone_ms']} | "
              f"{r['in_turn_with_reference_ms']} |" for r in rows]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
