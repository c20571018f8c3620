"""The benchmark's configurations: every row of RESULTS.md, on the same seeds and buffer."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    label: str
    kind: str  # "fp32" | "qvla" | "ort-static" | "ort-int4"
    args: tuple[str, ...] = ()
    steps: int | None = None  # denoising steps of the export; None = the checkpoint's own
    weight_bits: int | None = None
    group: str = ""


# The recipe the defaults replaced (round to nearest, 99.9th-percentile activation clip): the
# published baselines use it, and the `-rtn` rows measure what GPTQ and the default clips are worth.
RTN = ("--weights", "rtn", "--act-clip", "percentile")
SQ = ("--bits", "w8a8", "--no-rotate", "--no-atm", "--no-ohb", "--smooth", "0.5", "--no-smooth-heldout", *RTN)
CONFIGS = {c.name: c for c in [
    Config("fp32", "FP32 (teacher)", "fp32", group="reference"),
    Config("qv-w4a8", "QuantVLA W4A8 llm+dit-mlp (default: GPTQ weights, mse clip)", "qvla", (), weight_bits=4,
           group="quantvla"),
    Config("ort-static-w8a8", "ORT quantize_static W8A8 (QDQ, per-channel, all MatMuls)", "ort-static",
           weight_bits=8, group="baseline"),
    Config("ort-int4", "ORT MatMulNBits int4 weight-only (block 128, acc 4)", "ort-int4", weight_bits=4,
           group="baseline"),
    Config("duquant-w4a8-all", "DuQuant-style W4A8 all (DiT attention too)", "qvla",
           ("--layout", "all", "--no-atm", "--no-ohb", *RTN), weight_bits=4, group="baseline"),
    Config("sq-w8a8-llm", "SmoothQuant W8A8 llm", "qvla", (*SQ, "--layout", "llm"), weight_bits=8, group="baseline"),
    Config("sq-w8a8", "SmoothQuant W8A8 llm+dit-mlp", "qvla", (*SQ, "--layout", "llm+dit-mlp"), weight_bits=8,
           group="baseline"),
    Config("qv-w4a8-llm", "QuantVLA W4A8 llm", "qvla", ("--layout", "llm"), weight_bits=4, group="quantvla"),
    Config("qv-w4a4", "QuantVLA W4A4 llm+dit-mlp (default: GPTQ weights, percentile clip)", "qvla", ("--bits", "w4a4"),
           weight_bits=4, group="quantvla"),
    Config("qv-w8a8", "QuantVLA W8A8 llm+dit-mlp", "qvla", ("--bits", "w8a8"), weight_bits=8, group="quantvla"),
    Config("qv-w4a8-no-atm", "default, no ATM", "qvla", ("--no-atm",), weight_bits=4, group="ablation"),
    Config("qv-w4a8-no-ohb", "default, no OHB", "qvla", ("--no-ohb",), weight_bits=4, group="ablation"),
    Config("qv-w4a8-rotate", "default + head rotation", "qvla", ("--rotate",), weight_bits=4, group="ablation"),
    Config("qv-w4a8-per-step", "default, per-step scales", "qvla", ("--per-step-scales",), weight_bits=4,
           group="ablation"),
    Config("qv-w4a8-rtn", "W4A8, RTN weights, percentile clip (the defaults before)", "qvla", RTN, weight_bits=4,
           group="weights"),
    Config("qv-w4a8-pctl", "W4A8, GPTQ weights, percentile clip", "qvla", ("--act-clip", "percentile"), weight_bits=4,
           group="weights"),
    Config("qv-w8a8-rtn", "W8A8, RTN weights, percentile clip", "qvla", ("--bits", "w8a8", *RTN), weight_bits=8,
           group="weights"),
    Config("qv-w4a4-rtn", "W4A4, RTN weights, percentile clip", "qvla", ("--bits", "w4a4", *RTN), weight_bits=4,
           group="weights"),
    Config("qv-w4a4-mse", "W4A4, GPTQ weights, mse clip", "qvla", ("--bits", "w4a4", "--act-clip", "mse"),
           weight_bits=4, group="weights"),
    Config("qv-w4a8-kf4", "default, 4 most sensitive weights float", "qvla", ("--keep-float", "4"), weight_bits=4,
           group="mixed"),
    Config("qv-w4a4-kf8", "W4A4, 8 most sensitive weights float", "qvla", ("--bits", "w4a4", "--keep-float", "8"),
           weight_bits=4, group="mixed"),
    Config("qv-w4a8-all", "QuantVLA W4A8 all (DiT attention too), ATM+OHB", "qvla", ("--layout", "all"),
           weight_bits=4, group="atm-ohb"),
    Config("qv-w4a8-all-rtn", "QuantVLA W4A8 all, ATM+OHB, RTN weights, percentile clip", "qvla",
           ("--layout", "all", *RTN), weight_bits=4, group="atm-ohb"),
    Config("qv-w4a4-no-atm-ohb", "W4A4, no ATM, no OHB", "qvla", ("--bits", "w4a4", "--no-atm", "--no-ohb"),
           weight_bits=4, group="atm-ohb"),
    # the default W4A8 without --fuse (the float remainder as exported): what the fusions change
    Config("qv-w4a8-no-fuse", "QuantVLA W4A8 default with --no-fuse (the float remainder as exported)", "qvla",
           ("--no-fuse",), weight_bits=4, group="fusion"),
    # issue 16's weight-only rows: the linears the layout keeps float get INT8 weights (MatMulNBits),
    # and the memory-first build (docs/benchmarks.md, bench/real_latency.py's qvla-w4a8-memory)
    Config("qv-w4a8-wo8", "QuantVLA W4A8 default, --kept-float-weights int8", "qvla",
           ("--kept-float-weights", "int8"), weight_bits=4, group="weight-only"),
    Config("qv-w4a8-memory", "QuantVLA W4A8 memory-first (--kept-float-weights int4 --attention-weights int8 "
           "--prefer memory)", "qvla", ("--kept-float-weights", "int4", "--attention-weights", "int8", "--prefer",
                                        "memory"), weight_bits=4, group="weight-only"),
    Config("fp32-s8", "FP32, 8 steps", "fp32", steps=8, group="steps"),
    Config("qv-w4a8-s8", "QuantVLA W4A8 default, 8 steps", "qvla", (), steps=8, weight_bits=4, group="steps"),
    Config("fp32-s16", "FP32, 16 steps", "fp32", steps=16, group="steps"),
    Config("qv-w4a8-s16", "QuantVLA W4A8 default, 16 steps", "qvla", (), steps=16, weight_bits=4, group="steps"),
]}

# A public benchmark's rows (bench/run.py --benchmark mt10): 500 episodes per config, so the
# comparison the benchmark is for (issue 19) rather than every ablation of the tabletop's table;
# qv-w4a8-all: the action head's attention on integer kernels too, in the closed loop (issue 36).
MT10_CONFIGS = ("fp32", "qv-w4a8", "qv-w8a8", "qv-w4a4", "ort-static-w8a8", "ort-int4", "duquant-w4a8-all",
                "qv-w4a8-wo8", "qv-w4a8-memory", "qv-w4a8-all")
