"""qvla-compile: ONNX in, selectively quantized ONNX out.

Exit status: 0 on success; 2 with one line on stderr for bad input; 3 when the compile finished but
a selected linear did not end on an ONNX Runtime integer kernel (the model is not written).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from qvla_compiler.core.atomic import write_text_atomic
from qvla_compiler.core.calib_buffer import load_calibration_buffer
from qvla_compiler.compiler import analyze, compile_model, no_noise_hint
from qvla_compiler.core.config import BITS, LAYOUTS, ROTATE_BLOCKS, TARGETS, WEIGHT_BLOCKS, QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.model_io import load_model, save_model


# QuantConfig fields the command line sets; each option's default is the dataclass's own, so the CLI
# and the Python API compile the same model when nothing is given.
CONFIG_OPTIONS = ("bits", "layout", "weight_block", "target", "per_step_scales", "act_percentile", "calib_batch",
                  "smooth", "smooth_heldout", "rotate", "rotate_block", "reduce_range", "rotate_heldout",
                  "rotate_residual", "atm", "ohb")
_DEFAULT = QuantConfig()


def config_from_args(args: argparse.Namespace) -> QuantConfig:
    return QuantConfig(**{name: getattr(args, name) for name in CONFIG_OPTIONS})


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qvla-compile", description="QuantVLA post-training quantization of an ONNX VLA policy.")
    p.add_argument("model", help="input ONNX model (never modified)")
    p.add_argument("--calib", help="calibration buffer: .npz keyed by input name, or a folder of them")
    p.add_argument("-o", "--output", help="output ONNX model")
    p.add_argument("--bits", choices=BITS, default=_DEFAULT.bits)
    p.add_argument("--layout", choices=LAYOUTS, default=_DEFAULT.layout)
    p.add_argument("--weight-block", type=int, choices=WEIGHT_BLOCKS, default=_DEFAULT.weight_block, help="0 = per output channel")
    p.add_argument("--target", choices=TARGETS, default=_DEFAULT.target)
    p.add_argument("--per-step-scales", action=argparse.BooleanOptionalAction, default=_DEFAULT.per_step_scales,
                   help="one static activation scale per denoising step instead of one per layer")
    p.add_argument("--act-percentile", type=float, default=_DEFAULT.act_percentile)
    p.add_argument("--calib-batch", type=int, default=_DEFAULT.calib_batch,
                   help="samples per ORT run during calibration (memory grows with it)")
    p.add_argument("--smooth", type=float, default=_DEFAULT.smooth, metavar="ALPHA", help="SmoothQuant strength (0 = off)")
    p.add_argument("--smooth-heldout", action=argparse.BooleanOptionalAction, default=_DEFAULT.smooth_heldout,
                   help="choose each layer's smoothing strength in [0, ALPHA] by a held-out split of the buffer "
                        "(--no-smooth-heldout: plain SmoothQuant at ALPHA everywhere)")
    p.add_argument("--rotate", action=argparse.BooleanOptionalAction, default=_DEFAULT.rotate,
                   help="rotate O-projection inputs (folded into V and W_o; default: for 8-bit weights only)")
    p.add_argument("--rotate-block", type=int, choices=ROTATE_BLOCKS, default=_DEFAULT.rotate_block)
    p.add_argument("--reduce-range", action=argparse.BooleanOptionalAction, default=_DEFAULT.reduce_range,
                   help="7-bit int8 weights for ORT's U8S8 GEMM (default: on for x86 CPUs without VNNI, where "
                        "full-range weights saturate)")
    p.add_argument("--rotate-heldout", action=argparse.BooleanOptionalAction, default=_DEFAULT.rotate_heldout,
                   help="keep each head rotation only where it lowers a held-out split's layer error "
                        "(default off: keep every rotation --rotate makes)")
    p.add_argument("--rotate-residual", action=argparse.BooleanOptionalAction, default=_DEFAULT.rotate_residual,
                   help="QuaRot rotation of the backbone's residual stream (folded into every linear around it)")
    p.add_argument("--atm", action=argparse.BooleanOptionalAction, default=_DEFAULT.atm, help="attention temperature matching")
    p.add_argument("--ohb", action=argparse.BooleanOptionalAction, default=_DEFAULT.ohb, help="output head balancing")
    p.add_argument("--role-override", action="append", default=[], metavar="PATTERN=ROLE",
                   help="force the role of linears whose name matches the fnmatch PATTERN")
    p.add_argument("--noise-input", metavar="NAME",
                   help="the graph input carrying the noisy action x_t (default: found from the graph's structure)")
    p.add_argument("--report", help="write the compile report (JSON) here")
    p.add_argument("--plot", metavar="DIR", help="write PNGs of ATM alpha, OHB beta and logit std to DIR")
    p.add_argument("--explain", action="store_true", help="print the layer-role table and exit without writing a model")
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
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def run(args: argparse.Namespace) -> int:
    overrides = _overrides(args.role_override)
    config = config_from_args(args)
    model = load_model(args.model)
    if args.explain:
        layers = analyze(model, overrides, args.noise_input)
        print(explain_table(layers))
        selected = sum(config.selects(l.region, l.role) for l in layers)
        hint = "" if args.noise_input else no_noise_hint(model, layers)
        print(f"\n{len(layers)} linears; layout {config.layout} selects {selected} for {config.bits}{hint}")
        return 0
    if not args.output:
        raise QvlaInputError("an output path is required (-o OUT.onnx)")
    if Path(args.output).resolve() == Path(args.model).resolve():
        raise QvlaInputError("the output path is the input model; refusing to overwrite the input")
    buffer = load_calibration_buffer(args.calib, model) if args.calib else None
    if buffer is not None and buffer.fixed_batch not in (None, config.calib_batch):
        print(f"qvla-compile: the model's batch axis is fixed at {buffer.fixed_batch}: calibrating {buffer.fixed_batch} "
              "sample(s) per run")
    result = compile_model(model, buffer, config, overrides, noise_input=args.noise_input)
    census = result.report["census"]
    if args.report:
        _write_json(args.report, result.report)
    if args.plot:
        from qvla_compiler.plots import write_plots

        write_plots(result.report, args.plot)
    print(f"qvla-compile: {census['selected']} of {census['linears']} linears quantized ({config.bits}, {config.layout}); "
          f"{census['on_integer_kernel']} on an ORT integer kernel; {result.report['nodes_before']} -> "
          f"{result.report['nodes_after']} nodes in {result.report['compile_seconds']:.1f} s")
    if config.target == "ort-cpu" and result.left_float:
        print(f"qvla-compile: error: {len(result.left_float)} selected linear(s) did not land on an integer kernel: "
              f"{', '.join(result.left_float[:5])}", file=sys.stderr)
        return 3
    save_model(result.model, args.output)
    return 0


def _write_json(path: str, data: dict) -> None:
    write_text_atomic(path, json.dumps(data, indent=1))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except QvlaInputError as exc:
        print(f"qvla-compile: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
