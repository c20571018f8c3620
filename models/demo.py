"""qvla-demo: the README's main job on the bundled policy.

    export the bundled checkpoint to ONNX  ->  the bundled calibration buffer (float rollouts of
    this checkpoint; recorded afresh for any other)  ->  qvla-compile (default W4A8, llm+dit-mlp)
    ->  qvla-eval float and compiled on the same seeds  ->  one side-by-side table.

Artifacts go to --build (default build/, build/mt10 with --suite mt10), reused when present. If the
compile fails the float model is still evaluated and the table says why the compiled column is
missing. `--suite mt10` runs the same job on Meta-World's MT10 (the metaworld extra) with the MT10
checkpoint (`models/checkpoints/vla-mt10.pt`, or `--checkpoint` a policy trained by
`qvla-reproduce --suite mt10`); `--checkpoint` runs it on any policy checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from qvla_compiler import cli
from qvla_compiler.core.atomic import write_text_atomic
from qvla_compiler.core.config import BITS
from qvla_compiler.core.hashing import file_sha256
from qvla_compiler.runtime import calibrate, evaluate
from qvla_compiler.runtime.latency import (busy_warning, cpu_int8_features, describe_cpu, interleaved_latency,
                                           load_snapshot, other_load)
from qvla_compiler.runtime.stats import paired_cell

from . import bundle_calib, export
from .export import MT10_CHECKPOINT


def _step(title: str) -> None:
    print(f"\n== {title}", flush=True)


SUITE_CELL = 22  # a suite's cell, " 18/20  [0.70,0.97]", right-aligned


def _row(name: str, result: dict | None, suites) -> str:
    """The model's cells: successes and 95% Wilson interval per suite, the average rate, the mean
    |a - a_float|, the paired comparison with float; a dash where there is none (never nan)."""
    if result is None:
        return f"{name:<10}" + "".join(f"{'-':>{SUITE_CELL}}" for _ in suites) + f"{'-':>9}{'-':>15}{'-':>22}"
    cells = []
    for s in suites:
        r = result["suites"][s]
        cells.append(f"{r['successes']:>3}/{r['episodes']:<3} [{r['ci95'][0]:.2f},{r['ci95'][1]:.2f}]".rjust(SUITE_CELL))
    err = evaluate.format_cell((result.get("action_error") or {}).get("mean_abs"), ".4f")
    return (f"{name:<10}" + "".join(cells) + f"{result['average_success_rate']:>9.3f}{err:>15}"
            f"{paired_cell(result.get('paired')):>22}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qvla-demo", description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20, help="episodes per suite, for each model (default: %(default)s)")
    p.add_argument("--bits", default="w4a8", choices=BITS, metavar="BITS",
                   help="the compiled model's qvla-compile --bits: " + ", ".join(BITS) + " (default: %(default)s)")
    p.add_argument("--build", default=None,
                   help="artifact folder, reused on the next run (default: build/, or build/mt10 with --suite mt10)")
    p.add_argument("--seed", type=int, default=0,
                   help="first episode seed: episode i of a suite runs on seed SEED+i, the same for float and "
                        "compiled (default: %(default)s)")
    p.add_argument("--suite", choices=("tabletop", "mt10"), default="tabletop",
                   help="tabletop: the four bundled suites; mt10: Meta-World's MT10 (the metaworld extra) "
                        "(default: %(default)s)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="policy checkpoint (default: the suite's bundled one, models/checkpoints/vla.pt or vla-mt10.pt)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    mt10 = args.suite == "mt10"
    checkpoint = args.checkpoint or (MT10_CHECKPOINT if mt10 else export.DEFAULT_CHECKPOINT)
    if not checkpoint.is_file():
        hint = " (train one: qvla-reproduce --suite mt10, then --checkpoint RUN/vla.pt)" if mt10 else ""
        print(f"qvla-demo: no checkpoint at {checkpoint}{hint}", file=sys.stderr)
        return 2
    suite_args = bundle_calib.BUNDLED[args.suite][2]  # qvla-calib's and qvla-eval's suite arguments
    build = Path(args.build or ("build/mt10" if mt10 else "build"))
    build.mkdir(parents=True, exist_ok=True)
    float_model, buffer = build / "vla.onnx", build / "calib.npz"
    quant_model, report = build / f"vla.{args.bits}.onnx", build / f"vla.{args.bits}.report.json"
    # The build folder is a cache keyed by the checkpoint's digest: a changed checkpoint (a new
    # bundled policy after `git pull`) must not be evaluated through a stale export and buffer.
    source = build / "vla.onnx.source"
    digest = file_sha256(checkpoint)
    if not float_model.exists() or not source.exists() or source.read_text().strip() != digest:
        _step(f"export {checkpoint}")
        if export.main(["--checkpoint", str(checkpoint), "-o", str(float_model)]) != 0:
            return 1
        buffer.unlink(missing_ok=True)
        write_text_atomic(source, digest + "\n")
    bundled = bundle_calib.bundled_buffer_for(digest, checkpoint.with_name(bundle_calib.MT10_CALIBRATION.name) if mt10 else None)
    if bundled is not None:
        _step(f"calibration buffer: the bundled {bundled}, recorded from this checkpoint")
        buffer = bundled
    elif not buffer.exists():
        _step("record the calibration buffer (float rollouts; none is bundled for this checkpoint)")
        if calibrate.main([str(float_model), "-o", str(buffer), "--no-progress", *suite_args]) != 0:
            return 1
    _step(f"qvla-compile {args.bits}")
    compile_cmd = [str(float_model), "--calib", str(buffer), "-o", str(quant_model), "--bits", args.bits, "--report", str(report)]
    print("qvla-compile " + " ".join(compile_cmd))
    compiled = cli.main(compile_cmd) == 0
    results = {}
    for name, model, ref in (("float", float_model, None), (args.bits, quant_model, float_model)):
        if name != "float" and not compiled:
            print(f"\n(compile failed: no {args.bits} row)")
            results[name] = None
            continue
        _step(f"qvla-eval {name}")
        out = build / f"eval.{name}.json"
        cmd = [str(model), "--episodes", str(args.episodes), "--seed", str(args.seed), "--out", str(out), *suite_args]
        # the compiled model: actions against float on the same feeds, successes paired with float's on the same seeds
        cmd += ["--reference", str(ref), "--paired", str(build / "eval.float.json")] if ref else []
        print("qvla-eval " + " ".join(cmd))
        if evaluate.main(cmd) != 0:
            return 1
        results[name] = json.loads(out.read_text())
    print_table(results, args.episodes, args.seed)
    if compiled:
        print_latency({"float": float_model, args.bits: quant_model}, buffer)
        census = json.loads(report.read_text())["census"]
        print(f"\n{census['on_integer_kernel']}/{census['selected']} quantized linears on ORT integer kernels; report: {report}")
    return 0 if compiled else 3


def print_table(results: dict[str, dict | None], episodes: int, seed: int) -> None:
    """Success per suite of float and compiled (None: the compile failed) on the same seeds, the
    paired test, and under the table the in-loop time of a chunk call, said for what it is."""
    suites = list(results["float"]["suites"])
    compiled = next(name for name in results if name != "float")
    print(f"\n== success per suite ({episodes} episodes each, seeds {seed}..{seed + episodes - 1}; "
          "successes with the 95% Wilson interval)")
    print(f"{'model':<10}" + "".join(f"{s:>{SUITE_CELL}}" for s in suites)
          + f"{'average':>9}{'|a - a_float|':>15}{'paired vs float':>22}")
    for name, r in results.items():
        print(_row(name, r, suites))
    paired = (results[compiled] or {}).get("paired")
    if paired:
        print(f"paired vs float: b / c = episodes only float / only {compiled} solved, of {paired['pairs']} on the same "
              "seeds; p = exact McNemar, two-sided (above 0.05: the difference in successes is within noise)")
    times = ", ".join(f"{name} {evaluate.format_cell(r['latency_ms'].get('mean_chunk'), '.2f')}"
                      for name, r in results.items() if r is not None)
    below = ", which is measured apart below" if results[compiled] is not None else ""
    print(f"in-loop time per chunk call (ms): {times}: {evaluate.IN_LOOP_NOTE}{below}")


def print_latency(models: dict, buffer: Path, rounds: int = 50) -> dict:
    """Latency apart from the closed loop: the models called in turn on one recorded sample; one
    warning line when other processes took cores the measurement needed (runtime/latency.py)."""
    with np.load(buffer) as data:
        feed = {k: data[k][:1] for k in data.files}
    cpu = cpu_int8_features()
    print(f"\n== latency per chunk call, apart from the loop ({rounds} interleaved calls on one recorded sample, "
          f"ORT CPU; {describe_cpu(cpu)})")
    out, loads = {}, {}
    for threads in (1, 2):
        before = load_snapshot()
        rows = interleaved_latency(models, feed, threads=threads, rounds=rounds)
        loads[threads] = other_load(before, load_snapshot(), threads)
        out[threads] = rows
        print(f"{threads} thread(s): " + ", ".join(f"{n} {r['median_ms']:.2f} ms (x{r['ratio']:.2f})" for n, r in rows.items()))
    warning = busy_warning(loads)
    if warning:
        print(warning)
    return out


if __name__ == "__main__":
    sys.exit(main())
