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

from .export import MT10_CHECKPOINT


def _step(title: str) -> None:
    print(f"\n== {title}", flush=True)


def _row(name: str, result: dict | None, suites) -> str:
    if result is None:
        return f"{name:<22}" + "".join(f"{'-':>22}" for _ in suites)
    cells = []
    for s in suites:
        r = result["suites"][s]
        cells.append(f"{r['successes']:>3}/{r['episodes']:<3} [{r['ci95'][0]:.2f},{r['ci95'][1]:.2f}]".rjust(22))
    return f"{name:<22}" + "".join(cells)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="qvla-demo", description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20, help="episodes per suite (default 20)")
    p.add_argument("--bits", default="w4a8", help="the compiled model's qvla-compile --bits (default w4a8)")
    p.add_argument("--build", default=None, help="artifact folder (default build/, or build/mt10 with --suite mt10)")
    p.add_argument("--seed", type=int, default=0,
                   help="first episode seed: episode i of a suite runs on seed SEED+i, the same for float and "
                        "compiled (default 0)")
    p.add_argument("--suite", choices=("tabletop", "mt10"), default="tabletop",
                   help="tabletop: the four bundled suites (default); mt10: Meta-World's MT10 (the metaworld extra)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="policy checkpoint (default: the bundled one of the suite)")
    args = p.parse_args(argv)

    from qvla_compiler import cli
    from qvla_compiler.core.atomic import write_text_atomic
    from qvla_compiler.core.hashing import file_sha256
    from qvla_compiler.models import bundle_calib, export
    from qvla_compiler.runtime import calibrate, evaluate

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
            print(f"\n(compile failed: no {args.bits} column)")
            results[name] = None
            continue
        _step(f"qvla-eval {name}")
        out = build / f"eval.{name}.json"
        cmd = [str(model), "--episodes", str(args.episodes), "--seed", str(args.seed), "--out", str(out), *suite_args]
        cmd += ["--reference", str(ref)] if ref else []
        print("qvla-eval " + " ".join(cmd))
        if evaluate.main(cmd) != 0:
            return 1
        results[name] = json.loads(out.read_text())
    suites = list(results["float"]["suites"])
    print(f"\n== success per suite ({args.episodes} episodes each, seeds {args.seed}..{args.seed + args.episodes - 1}, 95% Wilson CI)")
    # the in-loop chunk time shares the cores with rendering, physics and the float reference: it is
    # what it is, not the latency (measured apart below)
    print(f"{'model':<22}" + "".join(f"{s:>22}" for s in suites) + f"{'average':>10}{'|a - a_float|':>15}{'in-loop ms':>11}")
    for name, r in results.items():
        if r is None:
            print(_row(name, None, suites))
            continue
        err = r["action_error"]["mean_abs"] if r.get("action_error") else 0.0
        print(_row(name, r, suites) + f"{r['average_success_rate']:>10.3f}{err:>15.4f}{r['latency_ms']['mean_chunk']:>11.2f}")
    if compiled:
        print_latency({"float": float_model, args.bits: quant_model}, buffer)
        census = json.loads(report.read_text())["census"]
        print(f"\n{census['on_integer_kernel']}/{census['selected']} quantized linears on ORT integer kernels; report: {report}")
    return 0 if compiled else 3


def print_latency(models: dict, buffer: Path, rounds: int = 50) -> dict:
    """Latency apart from the closed loop: the models called in turn on one recorded sample."""
    import numpy as np

    from qvla_compiler.runtime.latency import cpu_int8_features, describe_cpu, interleaved_latency

    with np.load(buffer) as data:
        feed = {k: data[k][:1] for k in data.files}
    cpu = cpu_int8_features()
    print(f"\n== latency per chunk call, apart from the loop ({rounds} interleaved calls on one recorded sample, "
          f"ORT CPU; {describe_cpu(cpu)})")
    out = {}
    for threads in (1, 2):
        rows = interleaved_latency(models, feed, threads=threads, rounds=rounds)
        out[threads] = rows
        print(f"{threads} thread(s): " + ", ".join(f"{n} {r['median_ms']:.2f} ms (x{r['ratio']:.2f})" for n, r in rows.items()))
    return out


if __name__ == "__main__":
    sys.exit(main())
