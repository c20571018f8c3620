"""``qvla-compile EXPORT --calib calib.npz -o OUT``: every graph of a ``qvla-export --lerobot`` folder.

EXPORT holds ``contract.json`` and its graphs (prefix, denoise, [chunk]); ``--calib`` names the buffer
``qvla-calib EXPORT --lerobot-dataset ...`` wrote, whose per-graph files ``calib.<graph>.npz`` lie beside
it. Each graph is compiled with the command's options, as ``qvla-compile EXPORT/<graph>.onnx --calib
calib.<graph>.npz -o OUT/<graph>.onnx --report OUT/<graph>.report.json`` would, and OUT gets a
``contract.json`` naming them: OUT is an export folder itself, the one the runner loads
(``LeRobotRunner(OUT)``) and ``qvla-eval EXPORT --compiled OUT`` compares against EXPORT's float graphs.

Every input is checked before the first compile; when a graph fails, the files this command wrote are
removed (OUT's contract.json is written last, so a folder with one is complete).
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

from qvla_compiler.core import io_contract
from qvla_compiler.core.atomic import write_json_atomic
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.runtime.lerobot_contract import CONTRACT, load_contract
from qvla_compiler.runtime.lerobot_runner import buffer_paths


def plan(args) -> tuple[dict, Path, Path, list[tuple[str, Path, Path, Path]]]:
    """(contract, export folder, OUT, [(graph, model, buffer, output)]), every path checked."""
    contract, base = load_contract(args.model)
    if not args.output:
        raise QvlaInputError(f"an output folder is required (-o OUT: it gets {', '.join(contract['graphs'])} and {CONTRACT})")
    if not args.calib:
        raise QvlaInputError(f"{args.model} is an export folder: --calib names the buffer qvla-calib wrote for it "
                             f"(calib.npz, its graphs' calib.<graph>.npz beside it)")
    for flag in ("explain", "plot", "report", "fix_input"):
        if getattr(args, flag):
            raise QvlaInputError(f"--{flag.replace('_', '-')} is for one graph: give the graph's file "
                                 f"(e.g. {base / next(iter(contract['graphs'].values()))['file']}), not the export folder")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise QvlaInputError(f"-o {out}: with an export folder, -o is a folder")
    if out.resolve() == base.resolve():
        raise QvlaInputError(f"-o {out}: the export folder itself; the float graphs are the reference qvla-eval and "
                             "the runner compare against: write the compiled ones elsewhere")
    buffers = buffer_paths(args.calib, contract["graphs"])  # the names qvla-calib wrote
    jobs = []
    for graph, entry in contract["graphs"].items():
        model, buffer = base / entry["file"], buffers[graph]
        for what, path in (("graph", model), ("calibration buffer", buffer)):
            if not path.is_file():
                raise QvlaInputError(f"the {graph} {what} {path} does not exist"
                                     + (" (qvla-calib writes it beside --calib)" if path == buffer else ""))
        jobs.append((graph, model, buffer, out / entry["file"]))
    protected = [(f"the {g} graph", m.resolve()) for g, m, _, _ in jobs] + [(f"the {g} buffer", b.resolve())
                                                                         for g, _, b, _ in jobs]
    io_contract.check_output_paths({"-o": str(out / CONTRACT)}, protected,
                                   companions={"-o": [str(o) for *_, o in jobs] + [str(_report(o)) for *_, o in jobs]})
    return contract, base, out, jobs


def _report(output: Path) -> Path:
    return output.with_suffix(".report.json")


def run_folder(args, compile_one) -> int:
    """Compile every graph of the export folder ``args.model`` with ``compile_one(args)`` (cli.run)."""
    created = bool(args.output) and not Path(args.output).exists()
    try:
        contract, base, out, jobs = plan(args)
    except BaseException:  # the output checks may have made -o's folder: a refusal leaves nothing
        if created and Path(args.output).is_dir() and not any(Path(args.output).iterdir()):
            Path(args.output).rmdir()
        raise
    out.mkdir(parents=True, exist_ok=True)
    (out / CONTRACT).unlink(missing_ok=True)  # a previous compile's: from here on OUT is not complete
    written: list[Path] = []
    done = False
    try:
        for graph, model, buffer, output in jobs:
            print(f"qvla-compile: {graph}: {model} --calib {buffer} -o {output}")
            one = copy.copy(args)
            one.model, one.calib, one.output, one.report = str(model), str(buffer), str(output), str(_report(output))
            written += [output, Path(f"{output}.data"), _report(output)]
            code = compile_one(one)
            if code:
                return code
        compiled = {**contract, "compiled": {"from": str(base), "calib": str(args.calib), "bits": args.bits,
                                             "layout": args.layout}}
        write_json_atomic(out / CONTRACT, compiled)
        done = True
        print(f"qvla-compile: wrote {out / CONTRACT} ({', '.join(contract['graphs'])}); run it with "
              f"LeRobotRunner({str(out)!r}), compare it with: qvla-eval {base} --lerobot-dataset DATASET --compiled {out}")
        return 0
    finally:
        if not done:
            for path in written:
                path.unlink(missing_ok=True)
            if created:
                shutil.rmtree(out, ignore_errors=True)
