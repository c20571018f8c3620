"""qvla-compile: ONNX in, selectively quantized ONNX out.

Exit status: 0 on success; 2 with one line on stderr for bad input; 3 when the compile finished but
a selected linear did not end on an ONNX Runtime integer kernel (the model is not written; a linear
--cpu's kernel table runs float on purpose does not count), or, with
--strict, when the coverage check found linears the roles may have missed (nothing is written).
Every coverage gap is a `qvla-compile: note:` line on stderr either way (passes/check_coverage.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
from pathlib import Path

from qvla_compiler.core import io_contract
from qvla_compiler.core.atomic import write_text_atomic
from qvla_compiler.core.calib_buffer import load_calibration_buffer
from qvla_compiler.core.cli_guard import parse_args, run_guarded
from qvla_compiler.compiler import compile_model
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.model_io import has_external_data, load_model, save_model
from qvla_compiler.core.probes import silence_ort_default_logger
from qvla_compiler.ir.results import Coverage, Roles
from qvla_compiler.passes.check_coverage import coverage_note
from qvla_compiler.passes.fix_inputs import parse_fixed_inputs
from qvla_compiler.passes.select_linears import no_noise_hint
from qvla_compiler.pipeline import analyze, compile_inputs
from qvla_compiler.plots import write_plots


# QuantConfig fields the command line sets: every field declared with config.option(), each
# option built from the field (type, default, help), so the CLI and the Python API compile the
# same model when nothing is given and cannot drift apart.
_FIELDS = [f for f in dataclasses.fields(QuantConfig) if "help" in f.metadata]
CONFIG_OPTIONS = tuple(f.name for f in _FIELDS)
# --cpu auto is a natural guess; argparse's "invalid choice" would not say why it is refused
_CHOICES_CHECKED_BY_CONFIG = {"cpu"}
_TYPES = {"str": str, "str | None": str, "int": int, "float": float, "float | None": float}


def config_from_args(args: argparse.Namespace) -> QuantConfig:
    return QuantConfig(**{name: getattr(args, name) for name in CONFIG_OPTIONS})


def add_config_options(p: argparse.ArgumentParser) -> None:
    """One --option per QuantConfig field (bool fields as --x / --no-x)."""
    for f in _FIELDS:
        flag = "--" + f.name.replace("_", "-")
        extra = {k: v for k, v in f.metadata.items() if k != "help"}
        if f.name in _CHOICES_CHECKED_BY_CONFIG:  # QuantConfig's own line says why a value is refused
            extra["metavar"] = "{" + ",".join(extra.pop("choices")) + "}"
        if str(f.type).startswith("bool"):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=f.metadata["help"])
        else:
            p.add_argument(flag, type=_TYPES[str(f.type)], default=f.default, help=f.metadata["help"], **extra)


# An option's help ends with "(default: X)" where the default depends on other options or the input;
# otherwise --help (DefaultsHelpFormatter) and docs/options.md (tools/gen_options.py) add the value.
DEFAULT_CLAUSE = re.compile(r"\s*\(default: (.*)\)$")


def shown_default(value) -> str:
    """An option's default as --help shows it: on/off for flags, none for no value."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None or value == []:
        return "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def help_with_default(action: argparse.Action) -> str:
    """The option's help, ending with its default."""
    text = (action.help or "").replace(" (default: %(default)s)", "")  # BooleanOptionalAction's own, Python < 3.11
    if not action.option_strings or action.default is argparse.SUPPRESS or DEFAULT_CLAUSE.search(text):
        return text
    return f"{text} (default: {shown_default(action.default)})"


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """--help with every option's default."""

    def _get_help_string(self, action):
        return help_with_default(action).replace("%", "%%")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qvla-compile", description="QuantVLA post-training quantization of an ONNX VLA policy.",
                                formatter_class=DefaultsHelpFormatter)
    p.add_argument("model", help="input ONNX model (never modified), or a `qvla-export --lerobot` folder: each of "
                   "its graphs, with the buffers qvla-calib wrote for it (qvla_compiler/compile_folder.py)")
    p.add_argument("--calib", help="calibration buffer: .npz keyed by input name, or a folder of them")
    p.add_argument("--calib-max-mb", type=float, metavar="MB",
                   help="most MB of arrays a calibration buffer may hold; up to it the buffer's compression ratio is "
                        "trusted (default: 4 x 1024 samples of the model's inputs, at least 256)")
    p.add_argument("-o", "--output", help="output ONNX model (a folder for an export folder); required unless --explain")
    p.add_argument("--external-data", action=argparse.BooleanOptionalAction, default=None,
                   help="weights in OUT.onnx.data beside the output OUT.onnx; a big model's ORT session is smaller "
                        "with it (default: when the input keeps its weights in external data; always past 2 GB)")
    add_config_options(p)
    p.add_argument("--role-override", action="append", default=[], metavar="PATTERN=ROLE",
                   help="force the role of linears whose name matches the fnmatch PATTERN")
    p.add_argument("--noise-input", metavar="NAME",
                   help="the graph input carrying the noisy action x_t (default: found from the graph's structure)")
    p.add_argument("--fix-input", action="append", default=[], metavar="NAME=VALUE",
                   help="make a graph input a constant (e.g. an embodiment id; VALUE may be a comma-separated list) "
                        "and fold what depends on it; the buffer's samples must hold that value")
    p.add_argument("--report", help="write the compile report (JSON) here")
    p.add_argument("--strict", action="store_true",
                   help="exit 3 and write nothing when the coverage check finds linears the roles may have missed "
                        "(each is a note either way)")
    p.add_argument("--plot", metavar="DIR", help="write PNGs of ATM alpha, OHB beta and logit std to DIR")
    p.add_argument("--explain", action="store_true", help="print the layer-role table and exit without writing a model")
    p.add_argument("--explain-error", action="store_true",
                   help="measure each quantized linear's error (as --layer-error) and print them worst first")
    return p


def _overrides(items: list[str]) -> list[tuple[str, str]]:
    out = []
    for item in items:
        pattern, sep, role = item.rpartition("=")
        if not sep or not pattern:
            raise QvlaInputError(f"--role-override expects PATTERN=ROLE, got {item!r}")
        out.append((pattern, role))
    return out


def explain_table(layers) -> str:
    rows = [("name", "role", "region", "step", "K", "N")]
    rows += [(l.name, l.role, l.region, "" if l.step is None else str(l.step), str(l.in_features), str(l.out_features)) for l in layers]
    return _columns(rows)


def error_table(entries: list[dict]) -> str:
    """Quantized linears, lowest own-rounding SQNR first (passes/measure_layer_error.py)."""
    measured = [e for e in entries if e["quantized"] and e.get("local_sqnr_db") is not None]
    measured.sort(key=lambda e: (e["local_sqnr_db"], e["name"]))
    fmt = lambda x: "-" if x is None else f"{x:.1f}"  # noqa: E731
    rows = [("name", "role", "region", "step", "own SQNR dB", "SQNR vs float dB")]
    rows += [(e["name"], e["role"], e["region"], "" if e["step"] is None else str(e["step"]), fmt(e["local_sqnr_db"]),
              fmt(e["sqnr_db"])) for e in measured]
    return _columns(rows)


def _columns(rows) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def run(args: argparse.Namespace) -> int:
    silence_ort_default_logger()  # stderr holds only qvla-compile: lines (every session qvla opens is silenced too)
    if Path(args.model).is_dir():  # a qvla-export --lerobot folder: each of its graphs
        from qvla_compiler.compile_folder import run_folder

        return run_folder(args, run)
    overrides = _overrides(args.role_override)
    config = config_from_args(args)
    if args.explain_error:
        config = dataclasses.replace(config, layer_error=True)
    if not args.explain and not args.output:
        raise QvlaInputError("an output path is required (-o OUT.onnx)")
    model = load_model(args.model)
    external_data = has_external_data(model) if args.external_data is None else args.external_data
    if not args.explain:  # every output checked before any work: never an input, another output, or unwritable
        io_contract.check_output_paths(
            {"-o": args.output, "--report": args.report}, io_contract.protected_inputs(args.model, model, args.calib),
            folders={"--plot": (args.plot, io_contract.PLOT_FILES)}, companions={"-o": [f"{args.output}.data"]})
    io_contract.validate_model(args.model, model)
    fixed = parse_fixed_inputs(args.fix_input, model) if args.fix_input else {}
    if args.calib_max_mb is not None and not (math.isfinite(args.calib_max_mb) and args.calib_max_mb > 0):
        raise QvlaInputError(f"--calib-max-mb must be a positive number of MB, got {args.calib_max_mb}")
    max_bytes = None if args.calib_max_mb is None else int(args.calib_max_mb * 2**20)
    buffer = load_calibration_buffer(args.calib, model, max_bytes=max_bytes) if args.calib and not args.explain else None
    if args.explain:
        analysis = analyze(model, compile_inputs(None, config, overrides, args.noise_input, fixed or None))
        layers = analysis[Roles].layers
        print(explain_table(layers))
        selected = sum(config.selects(l.region, l.role) for l in layers)
        hint = "" if args.noise_input else no_noise_hint(model, layers)
        print(f"\n{len(layers)} linears; layout {config.layout} selects {selected} for {config.bits}{hint}")
        gaps = [gap.as_dict() for gap in analysis[Coverage].gaps]
        for gap in gaps:
            print(f"qvla-compile: note: {coverage_note(gap)}", file=sys.stderr)
        return 3 if args.strict and gaps else 0
    if buffer is not None and buffer.fixed_batch not in (None, config.calib_batch):
        print(f"qvla-compile: the model's batch axis is fixed at {buffer.fixed_batch}: calibrating {buffer.fixed_batch} "
              "sample(s) per run")
    result = compile_model(model, buffer, config, overrides, noise_input=args.noise_input, fixed_inputs=fixed or None)
    census, coverage = result.report["census"], result.report["coverage"]
    refused = args.strict and not coverage["ok"]  # --strict: nothing is written
    if "fixed_inputs" in result.report:
        f = result.report["fixed_inputs"]
        print(f"qvla-compile: fixed {', '.join(f'{k}={v}' for k, v in f['values'].items())}: {f['folded_nodes']} "
              "node(s) folded" + (f", {f['shapes_redirected']} batch size(s) read off another input"
                                  if f["shapes_redirected"] else ""))
    if args.explain_error:
        print(error_table(result.report["layers"]))
    if "error_budget" in result.report:
        b = result.report["error_budget"]
        got = "out of reach" if b["heldout_error"] is None else f"{b['heldout_error']:.4f}"
        print(f"qvla-compile: error budget {b['budget']:g}{'' if b['met'] else ' NOT met'}: kept {b['kept']} of "
              f"{b['weights']} weights float; that candidate's held-out action error (calibrated on the other half) "
              f"{got} ({len(b['measured'])} candidates measured); the output is calibrated on the whole buffer")
    rest = (f"; {census['weight_only']} more weight-only, {census['weight_only_on_integer_kernel']} of them on an "
            "integer kernel") if census.get("weight_only") else ""
    print(f"qvla-compile: {census['selected']} of {census['linears'] + coverage['subgraph_linears']} linears quantized "
          f"({config.bits}, {config.layout}{_unclassified(coverage)}); "
          f"{census['on_integer_kernel']} on an ORT integer kernel{_table_float(census, config)}{rest}; "
          f"{result.report['nodes_before']} -> "
          f"{result.report['nodes_after']} nodes in {result.report['compile_seconds']:.1f} s")
    notes = [coverage_note(gap) for gap in coverage["gaps"]]
    dropped = result.report.get("fusions", {}).get("dropped")
    if dropped:
        notes.append(f"the ORT kernel fusions were not applied: {dropped}")
    for note in notes:
        print(f"qvla-compile: note: {note}", file=sys.stderr)
    if refused:
        print(f"qvla-compile: error: --strict: {len(coverage['gaps'])} coverage gap(s) (notes above); nothing written",
              file=sys.stderr)
        return 3
    if config.target == "ort-cpu" and result.left_float:
        if args.report:  # no model, but the report shows which linears stayed float
            _write_json(args.report, result.report)
        print(f"qvla-compile: error: {len(result.left_float)} selected linear(s) did not land on an integer kernel: "
              f"{', '.join(result.left_float[:5])}", file=sys.stderr)
        return 3
    # the model first: a report or plots never describe a model that was not written
    save_model(result.model, args.output, external_data=external_data)
    if args.report:
        _write_json(args.report, result.report)
    if args.plot:
        write_plots(result.report, args.plot)
    return 0


def _table_float(census: dict, config: QuantConfig) -> str:
    """The summary's count of quantized linears --cpu's kernel table runs as float MatMuls."""
    n = census.get("float_by_kernel_table", 0)
    return f" ({n} float MatMul by the {config.cpu} kernel table: faster there)" if n else ""


def _unclassified(coverage: dict) -> str:
    """The summary's count of linears the layout could not place: role `other` (by region), and
    those inside Loop/Scan/If bodies the roles pass does not enter."""
    parts = []
    if coverage["roles_other"]:
        regions = ", ".join(f"{n} {region}" for region, n in coverage["roles_other_by_region"].items())
        parts.append(f"{coverage['roles_other']} other: {regions}")
    if coverage["subgraph_linears"]:
        parts.append(f"{coverage['subgraph_linears']} in Loop/Scan/If bodies, not analyzed")
    return "".join(f"; {p}" for p in parts)


def _write_json(path: str, data: dict) -> None:
    write_text_atomic(path, json.dumps(data, indent=1))


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0, 2 (bad input or usage, one line), 3 (see the module docstring), 1 (an internal
    error, one line; --debug prints its traceback), 143 / 130 (SIGTERM / SIGINT, temporary files removed)."""
    args = parse_args(build_parser(), argv)
    return run_guarded("qvla-compile", lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
