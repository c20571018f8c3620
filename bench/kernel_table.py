"""The kernel table behind qvla_compiler/core/kernel_choice.py: each ORT CPU form of one linear
timed against float32, per CPU class, written as package data (qvla_compiler/data/kernel_tables/).

For each shape M x K x N of the grid, y = x @ W + b is built in every form (bench/kernels.py's
builders): float32 MatMul+Add (the baseline), U8S8 MatMulIntegerToFloat behind the static
QuantizeLinear (W8 int8 codes; W4 INT4 codes behind a Cast ORT folds: `int4_cast`), MatMulNBits at
accuracy level 4 on blocks of 128 reading the float input and behind the static Q/DQ, and the Q/DQ
-> float MatMul a static-A8 linear kept float runs. 1 thread, spinning off. Each round calls every
form once (a batch of calls, the same count for all forms of a shape) in an order rotated by one a
round; a run is one process and its ratio per form the median of the per-round ratios to float32;
runs of the classes are interleaved, and the table keeps the median of the --runs run medians and
their range. A class below this machine's is measured by masking CPUID leaf 7 in the worker before
ORT loads (MLAS dispatches its kernels by CPUID once, at load): Linux CPUID faulting
(arch_prctl ARCH_SET_CPUID; the cpuid_fault flag) and a SIGSEGV handler that runs the real CPUID
and clears the class's bits; needs a C compiler. `generic` is the rule, not a measurement. The
worker imports numpy, onnx and ONNX Runtime inside its functions: after the mask is in place.

    python -m bench.kernel_table [--isa vnni avx512 avx2] [--runs 3] [--rounds 15] [--raw build/kernel_table]
    python -m bench.kernel_table --notes-only      # the results notes again from the shipped tables
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from qvla_compiler.core import cpu  # imports no ONNX Runtime: the worker masks CPUID first
from qvla_compiler.core.kernel_choice import TABLE_KEYS, choose_kernel, host_class, KernelTable

REPO = Path(__file__).resolve().parents[1]
TABLES = REPO / "qvla_compiler" / "data" / "kernel_tables"
M_GRID = (1, 8, 50, 256, 1024)
# square, and the MLP up (K -> 4K) / down (4K -> K) projections
KN_GRID = ((256, 256), (256, 1024), (1024, 256), (1024, 1024), (2048, 2048), (1024, 4096), (4096, 1024))
NBITS_BLOCK = 128  # what passes/lower_ort_cpu.py packs a per-channel weight in (K >= 128)
KEY_DOC = {
    "matmul_integer_to_float": "QuantizeLinear (uint8, zero point 128) -> MatMulIntegerToFloat, int8 weight (W8)",
    "int4_cast": "QuantizeLinear -> MatMulIntegerToFloat, INT4 weight behind a Cast to int8 (W4)",
    "matmul_nbits": "MatMulNBits accuracy_level 4, block 128, on the float input (weight-only, blocked)",
    "qdq_matmul_nbits": "QuantizeLinear -> DequantizeLinear -> MatMulNBits (level 4, block 128): static A8",
    "qdq_float": "QuantizeLinear -> DequantizeLinear -> float32 MatMul + Add: a static-A8 linear kept float",
}
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512bw", "avx512dq", "avx512vl", "avx512_vnni", "avx_vnni", "avx512_bf16",
             "amx_int8", "cpuid_fault")


def _bits(*positions: int) -> int:
    return sum(1 << p for p in positions)


# CPUID leaf 7 bits cleared per emulated class: ((subleaf 0) EAX, EBX, ECX, EDX), ((subleaf 1) ...).
# Subleaf 0 EDX 22/24/25 AMX, 2/3/8/23 AVX-512 extras; subleaf 1 EAX 4 AVX-VNNI, 5 AVX512-BF16.
_LATER = ((0, _bits(21, 26, 27), _bits(1, 6, 11, 12, 14), _bits(2, 3, 8, 22, 23, 24, 25)),
          (_bits(4, 5, 21, 23), 0, 0, _bits(4, 5, 10, 19)))
MASKS = {
    "avx512": _LATER,  # AVX-512 F/DQ/CD/BW/VL kept (Skylake-SP): MLAS's AVX512Core kernels, no VNNI
    "avx2": ((0, _LATER[0][1] | _bits(16, 17, 28, 30, 31), *_LATER[0][2:]), _LATER[1]),  # no AVX-512 at all
}
_CPUID_MASK_C = r"""
#define _GNU_SOURCE
#include <asm/prctl.h>
#include <signal.h>
#include <stdint.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>
static uint32_t clear[2][4];
static volatile unsigned long traps;
static void on_segv(int sig, siginfo_t *si, void *p) {
    greg_t *r = ((ucontext_t *)p)->uc_mcontext.gregs;
    unsigned char *ip = (unsigned char *)r[REG_RIP];
    if (ip[0] != 0x0f || ip[1] != 0xa2) { signal(SIGSEGV, SIG_DFL); return; }  /* a real fault */
    uint32_t leaf = r[REG_RAX], sub = r[REG_RCX], v[4];
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 1);
    __asm__ volatile("cpuid" : "=a"(v[0]), "=b"(v[1]), "=c"(v[2]), "=d"(v[3]) : "a"(leaf), "c"(sub));
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0);
    if (leaf == 7 && sub < 2) for (int i = 0; i < 4; i++) v[i] &= ~clear[sub][i];
    r[REG_RAX] = v[0]; r[REG_RBX] = v[1]; r[REG_RCX] = v[2]; r[REG_RDX] = v[3];
    r[REG_RIP] += 2; traps++;
}
int qvla_mask_cpuid(const uint32_t *bits) {
    memcpy(clear, bits, sizeof clear);
    struct sigaction sa; memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_segv; sa.sa_flags = SA_SIGINFO | SA_NODEFER;
    return sigaction(SIGSEGV, &sa, 0) ? -1 : (int)syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0);
}
unsigned long qvla_cpuid_traps(void) { return traps; }
void qvla_cpuid(uint32_t leaf, uint32_t sub, uint32_t *v) {
    __asm__ volatile("cpuid" : "=a"(v[0]), "=b"(v[1]), "=c"(v[2]), "=d"(v[3]) : "a"(leaf), "c"(sub));
}
"""


def _mask_cpuid(isa: str, work: Path):
    """Mask this process's CPUID to `isa` (and every thread it starts); the library, for its counters."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None or "cpuid_fault" not in cpu.cpu_flags():
        sys.exit(f"kernel_table: measuring {isa} here needs a C compiler and CPUID faulting (cpuid_fault)")
    src, lib_path = work / "cpuid_mask.c", work / "cpuid_mask.so"
    src.write_text(_CPUID_MASK_C)
    subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-o", str(lib_path), str(src)], check=True)
    lib = ctypes.CDLL(str(lib_path))
    lib.qvla_cpuid_traps.restype = ctypes.c_ulong
    if lib.qvla_mask_cpuid((ctypes.c_uint32 * 8)(*MASKS[isa][0], *MASKS[isa][1])) != 0:
        sys.exit("kernel_table: arch_prctl(ARCH_SET_CPUID) refused")
    return lib


def _cpuid_seen(lib) -> dict:
    """The int8-relevant leaf 7 bits as a program (MLAS) now reads them."""
    v0, v1 = (ctypes.c_uint32 * 4)(), (ctypes.c_uint32 * 4)()
    lib.qvla_cpuid(7, 0, v0)
    lib.qvla_cpuid(7, 1, v1)
    return {"avx512f": bool(v0[1] >> 16 & 1), "avx512bw": bool(v0[1] >> 30 & 1), "avx512_vnni": bool(v0[2] >> 11 & 1),
            "avx_vnni": bool(v1[0] >> 4 & 1), "amx_int8": bool(v0[3] >> 25 & 1)}


def time_rotating(calls: dict, rounds: int, warmup: int = 2) -> dict[str, list[float]]:
    """Seconds per call of each callable; round r calls them in the order rotated by r."""
    names = list(calls)
    for _ in range(warmup):
        for name in names:
            calls[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        for i in range(len(names)):
            name = names[(r + i) % len(names)]
            start = time.perf_counter()
            calls[name]()
            times[name].append(time.perf_counter() - start)
    return times


def _forms(w, b, sx: float) -> dict:
    """Raw key ("float", "qdq_float", "<bits>/<table key>") -> model."""
    from bench import kernels

    w8, sw8 = kernels.per_channel(w, 8)
    w4, sw4 = kernels.per_channel(w, 4)
    forms = {"float": kernels.fp32_linear(w, b), "qdq_float": kernels.qdq_float_linear(w8 * sw8, b, sx),
             "8/matmul_integer_to_float": kernels.integer_to_float_linear(w8, sw8, b, sx, 128),
             "4/int4_cast": kernels.integer_to_float_linear(w4, sw4, b, sx, 128, int4=True)}
    for bits in (4, 8):
        forms[f"{bits}/matmul_nbits"] = kernels.nbits_linear(w, b, bits, NBITS_BLOCK, 4)
        forms[f"{bits}/qdq_matmul_nbits"] = kernels.nbits_linear(w, b, bits, NBITS_BLOCK, 4, act_qdq=sx)
    return forms


def _session(model, optimized: str | None = None):
    import onnxruntime as ort

    from qvla_compiler.core.probes import session_options
    from qvla_compiler.runtime.latency import SESSION_CONFIG

    opts = session_options()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    for entry, value in SESSION_CONFIG.items():
        opts.add_session_config_entry(entry, value)
    if optimized:
        opts.optimized_model_filepath = optimized
    return ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])


def _linear(shape, seed: int = 0):
    import numpy as np

    m, k, n = shape
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((m, k)).astype(np.float32)
    w = (rng.standard_normal((k, n)) / np.sqrt(k)).astype(np.float32)
    b = rng.standard_normal(n).astype(np.float32)
    return x, w, b, float(np.abs(x).max() / 127)


def measure_shape(shape, rounds: int, target_s: float, traps=lambda: 0) -> dict:
    """`traps`: the count of CPUID calls trapped so far (a masked worker's), read around the timing."""
    import numpy as np

    x, w, b, sx = _linear(shape)
    sessions = {key: _session(model) for key, model in _forms(w, b, sx).items()}
    feed, ref = {"x": x}, x @ w + b
    errors = {key: round(float(np.abs(s.run(None, feed)[0] - ref).max() / np.abs(ref).max()), 5) for key, s in sessions.items()}
    start = time.perf_counter()
    for _ in range(3):
        sessions["float"].run(None, feed)
    inner = max(1, min(1000, math.ceil(target_s / ((time.perf_counter() - start) / 3))))

    def batch(session):
        for _ in range(inner):
            session.run(None, feed)

    before = traps()
    times = {key: np.array(t) for key, t in time_rotating({key: functools.partial(batch, s) for key, s in sessions.items()},
                                                          rounds).items()}
    return {"M": shape[0], "K": shape[1], "N": shape[2], "calls_per_sample": inner, "cpuid_traps": traps() - before,
            "float32_us": round(float(np.median(times["float"])) / inner * 1e6, 2),
            "ratios": {key: round(float(np.median(t / times["float"])), 4) for key, t in times.items() if key != "float"},
            "max_rel_err": errors}


def _optimized_ops(work: Path) -> dict[str, list[str]]:
    """Each form's op types in ORT's optimized graph (at 8 x 256 x 256): the kernels really run."""
    import onnx

    x, w, b, sx = _linear((8, 256, 256))
    ops = {}
    with tempfile.TemporaryDirectory(dir=work) as tmp:
        for key, model in _forms(w, b, sx).items():
            path = str(Path(tmp) / "opt.onnx")
            _session(model, path)
            ops[key] = [node.op_type for node in onnx.load(path).graph.node]
    return ops


def worker(isa: str, run: int, args) -> dict:
    native, work = host_class(), Path(args.raw)
    lib = _mask_cpuid(isa, work) if isa != native else None  # before ONNX Runtime loads
    import onnxruntime as ort

    from bench import kernels

    seen = _cpuid_seen(lib) if lib else None
    shapes = [(m, k, n) for k, n in KN_GRID for m in M_GRID] + [s for s in kernels.SHAPES if s[1] % NBITS_BLOCK == 0]
    t0, load = time.perf_counter(), os.getloadavg()[0]
    cells = [measure_shape(s, args.rounds, args.target_ms / 1e3, lib.qvla_cpuid_traps if lib else lambda: 0) for s in shapes]
    return {"isa": isa, "run": run, "rounds": args.rounds, "target_ms": args.target_ms, "onnxruntime": ort.__version__,
            "cpuid_masked": isa != native, "cpuid_seen": seen, "seconds": round(time.perf_counter() - t0, 1),
            "load_average_1min": [round(load, 2), round(os.getloadavg()[0], 2)],  # before, after: the machine's other work
            # CPUID calls trapped inside the timed rounds (each one a signal, a few us): 0 = none timed
            "cpuid_traps_while_timing": sum(c["cpuid_traps"] for c in cells),
            "ops": _optimized_ops(work), "shapes": cells}


def _cpu_record(isa: str, native: str, raw: dict) -> dict:
    flags = cpu.cpu_flags()
    return {"model": cpu.cpu_model(), "class": native, "flags": [f for f in ISA_FLAGS if f in flags],
            "int8_dot_product": [f for f in cpu.INT8_FLAGS if f in flags],
            "cpuid_masked_to": isa if raw["cpuid_masked"] else None, "cpuid_seen": raw["cpuid_seen"]}


def build_table(isa: str, native: str, runs: list[dict], command: str) -> dict:
    cells = []
    for i, first in enumerate(runs[0]["shapes"]):
        per = [r["shapes"][i] for r in runs]
        for bits in (4, 8):
            ratios = {}
            for key in TABLE_KEYS:
                raw_key = key if key == "qdq_float" else f"{bits}/{key}"
                if raw_key not in first["ratios"]:
                    continue
                vals = [p["ratios"][raw_key] for p in per]
                ratios[key] = {"ratio": round(statistics.median(vals), 3), "range": [round(min(vals), 3), round(max(vals), 3)],
                               "max_rel_err": first["max_rel_err"][raw_key]}
            cells.append({"M": first["M"], "K": first["K"], "N": first["N"], "bits": bits,
                          "float32_us": round(statistics.median(p["float32_us"] for p in per), 1), "ratios": ratios})
    model = cpu.cpu_model()
    source = f"measured on this CPU ({model}, class {native})"
    if runs[0]["cpuid_masked"]:
        source = (f"measured on a {native} CPU ({model}) with CPUID leaf 7 masked to {isa}, so MLAS ran its {isa} "
                  f"kernels (cpuid_seen; the U8S8 max_rel_err of full-range W8 codes shows the int16 saturation of "
                  f"non-VNNI kernels): those kernels on this core, not a real {isa} CPU; checked against earlier "
                  f"measurements on CPUs without VNNI in bench/results/kernel_table_{isa}.md")
    return {"isa": isa, "source": source, "cpu": _cpu_record(isa, native, runs[0]), "onnxruntime": runs[0]["onnxruntime"],
            "command": command,
            "protocol": (f"1 thread, spinning off; {runs[0]['rounds']} rounds a run, each form once a round (a batch "
                         f"of >= {runs[0]['target_ms']} ms of float32 calls) in a rotating order; ratio = median over "
                         f"{len(runs)} runs (one process each, classes interleaved) of each run's median per-round "
                         "ratio to float32 MatMul+Add; range = min, max of the run medians"),
            **({"load_average_1min": [r["load_average_1min"] for r in runs]} if "load_average_1min" in runs[0] else {}),
            "nbits": {"block_size": NBITS_BLOCK, "accuracy_level": 4}, "keys": KEY_DOC,
            "ops_in_ort": runs[0]["ops"], "cells": cells}


GENERIC = {"isa": "generic", "source": "the rule, not a measurement: the integer kernel wherever the layout quantizes "
           "(passes/lower_ort_cpu.py as it was before kernel choice), so --cpu generic gives the same bytes", "cells": []}
# earlier bench/kernels.py runs on CPUs without VNNI, for the emulated classes' cross-check
EARLIER = {"kernels.json": "an AVX-512 Xeon without VNNI (commit f04a014)",
           "kernels_pi05_shapes.json": "a CPU without VNNI/AMX-INT8 (the file records no more)"}
_EARLIER_KEYS = {"W8A8 MatMulIntegerToFloat U8S8": (8, "matmul_integer_to_float"),
                 "W4A8 INT4->Cast->MatMulIntegerToFloat U8S8": (4, "int4_cast"),
                 "W8 MatMulNBits block 128 accuracy_level 4": (8, "matmul_nbits"),
                 "W4 MatMulNBits block 128 accuracy_level 4": (4, "matmul_nbits")}
SCHEMES = (("W8A8", 8, 8), ("W4A8", 4, 8), ("W8A16", 8, None), ("W4A16", 4, None))
_COLUMNS = (("W8 u8s8", 8, "matmul_integer_to_float"), ("W8 qdq+nbits", 8, "qdq_matmul_nbits"), ("W8 nbits", 8, "matmul_nbits"),
            ("W4 int4_cast", 4, "int4_cast"), ("W4 qdq+nbits", 4, "qdq_matmul_nbits"), ("W4 nbits", 4, "matmul_nbits"),
            ("qdq+float", 8, "qdq_float"))


def _fmt(entry: dict | None) -> str:
    return "?" if entry is None else f"{entry['ratio']:.2f} ({entry['range'][0]:.2f}-{entry['range'][1]:.2f})"


def markdown(table: dict, results: Path) -> str:
    isa, kt = table["isa"], KernelTable.from_json(table)
    cells = {(c["M"], c["K"], c["N"], c["bits"]): c for c in table["cells"]}
    shapes = list(dict.fromkeys(key[:3] for key in cells))
    c = table["cpu"]
    masked = f"; CPUID masked to {isa}, seen as {c['cpuid_seen']}" if c["cpuid_masked_to"] else ""
    lines = [f"# ONNX Runtime CPU kernels per linear: the `{isa}` table", "",
             f"Command: `{table['command']}` (onnxruntime {table['onnxruntime']}), written to "
             f"`qvla_compiler/data/kernel_tables/{isa}.json`; CPU: {c['model']}, class {c['class']}, flags "
             f"{' '.join(c['flags'])}{masked}.", "", f"Source: {table['source']}.", "", f"Protocol: {table['protocol']}.", "",
             "## Where each form wins (`choose_kernel` on each measured cell, per-channel weights)", ""]
    for name, bits, act in SCHEMES:
        won: dict[str, list] = {}
        for m, k, n in shapes:
            won.setdefault(choose_kernel(m, k, n, bits, act, kt).form, []).append(f"{m}x{k}x{n}")
        parts = [f"{form} at {len(at)}" + (f" ({', '.join(at)})" if len(at) <= 12 else "") for form, at in
                 sorted(won.items(), key=lambda kv: -len(kv[1]))]
        lines.append(f"- {name}: " + "; ".join(parts) + f" of {len(shapes)} shapes")
    lines += ["", "## Ratio to float32 MatMul+Add: median (range) of the runs", "",
              "| M x K x N | float32 us | " + " | ".join(col for col, _, _ in _COLUMNS) + " | " +
              " | ".join(s for s, _, _ in SCHEMES) + " |", "|---" * (2 + len(_COLUMNS) + len(SCHEMES)) + "|"]
    for m, k, n in shapes:
        row = [f"{m}x{k}x{n}", str(cells[(m, k, n, 8)]["float32_us"])]
        row += [_fmt(cells[(m, k, n, bits)]["ratios"].get(key)) for _, bits, key in _COLUMNS]
        row += [choose_kernel(m, k, n, bits, act, kt).form for _, bits, act in SCHEMES]
        lines.append("| " + " | ".join(row) + " |")
    err = {key: max(c["ratios"][key]["max_rel_err"] for c in table["cells"] if key in c["ratios"]) for key in TABLE_KEYS}
    lines += ["", "Max relative error vs float32 over the cells (full-range codes: ORT's U8S8 kernels without VNNI "
              "saturate int16 pairs, which shows as a larger `matmul_integer_to_float` error): " +
              ", ".join(f"{k} {v:.4f}" for k, v in err.items()) + ".", "",
              "Op types in ORT's optimized graph (8x256x256): " +
              "; ".join(f"{k}: {' '.join(v)}" for k, v in table["ops_in_ort"].items()) + "."]
    if c["cpuid_masked_to"]:
        lines += ["", "## Against earlier measurements on CPUs without VNNI (1 thread, the same shapes)", "",
                  "| earlier file (its CPU) | M x K x N | form | earlier x fp32 | this table |", "|---|---|---|---|---|"]
        for name, what in EARLIER.items():
            path = results / name
            rows = json.loads(path.read_text())["rows"] if path.is_file() else []
            for r in rows:
                cell = cells.get((r["M"], r["K"], r["N"], _EARLIER_KEYS.get(r["variant"], (0,))[0]))
                if r["threads"] == 1 and cell and r["variant"] in _EARLIER_KEYS:
                    key = _EARLIER_KEYS[r["variant"]][1]
                    lines.append(f"| {name} ({what}) | {r['M']}x{r['K']}x{r['N']} | W{cell['bits']} {key} | "
                                 f"{r['ratio_to_fp32']} | {_fmt(cell['ratios'][key])} |")
    return "\n".join(lines) + "\n"


_ORDER = ("avx2", "avx512", "vnni", "amx")


def measurable(native: str) -> list[str]:
    """This machine's class and the classes below it that masking CPUID reaches."""
    below = [c for c in MASKS if native in _ORDER and _ORDER.index(c) < _ORDER.index(native)]
    return [native, *(below if "cpuid_fault" in cpu.cpu_flags() else [])]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--isa", nargs="+", default=None, help="classes to measure (default: this machine's and the ones "
                   "below it CPUID masking reaches: " + ", ".join(MASKS) + ")")
    p.add_argument("--runs", type=int, default=3, help="processes per class (>= 3 for a range)")
    p.add_argument("--rounds", type=int, default=15, help="rounds per run")
    p.add_argument("--target-ms", type=float, default=2.0, help="float32 time of one timed batch of calls")
    p.add_argument("--raw", default="build/kernel_table", help="per-run JSON (a rerun reuses the finished runs)")
    p.add_argument("--tables", default=str(TABLES))
    p.add_argument("--results", default=str(REPO / "bench" / "results"))
    p.add_argument("--notes-only", action="store_true", help="rewrite bench/results/kernel_table_<isa>.md from the "
                   "shipped tables (after a change to kernel_choice's rule), measuring nothing")
    p.add_argument("--worker", nargs=2, metavar=("ISA", "RUN"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.notes_only:
        for path in sorted(Path(args.tables).glob("*.json")):
            if path.stem != "generic":
                (Path(args.results) / f"kernel_table_{path.stem}.md").write_text(markdown(json.loads(path.read_text()),
                                                                                          Path(args.results)))
        return 0
    raw = Path(args.raw)
    raw.mkdir(parents=True, exist_ok=True)
    if args.worker:
        isa, run = args.worker[0], int(args.worker[1])
        (raw / f"{isa}.run{run}.json").write_text(json.dumps(worker(isa, run, args)))
        return 0
    native = host_class()
    isas = args.isa or measurable(native)
    if set(isas) - set(measurable(native)):
        p.error(f"this {native} machine measures {', '.join(measurable(native))} only")
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    same = ["--rounds", str(args.rounds), "--target-ms", str(args.target_ms), "--raw", str(raw)]
    for run in range(args.runs):
        for isa in isas[run % len(isas):] + isas[:run % len(isas)]:  # the classes' runs interleaved
            path = raw / f"{isa}.run{run}.json"
            if path.is_file() and (d := json.loads(path.read_text()))["rounds"] == args.rounds and d["target_ms"] == args.target_ms:
                print(f"{isa} run {run}: kept {path}", flush=True)
                continue
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "bench.kernel_table", *same, "--worker", isa, str(run)], check=True,
                           cwd=REPO)
            print(f"{isa} run {run}: {time.perf_counter() - start:.0f} s", flush=True)
    tables, results = Path(args.tables), Path(args.results)
    tables.mkdir(parents=True, exist_ok=True)
    (tables / "generic.json").write_text(json.dumps(GENERIC, indent=1) + "\n")
    for isa in isas:
        table = build_table(isa, native, [json.loads((raw / f"{isa}.run{r}.json").read_text()) for r in range(args.runs)],
                            command)
        (tables / f"{isa}.json").write_text(json.dumps(table, indent=1) + "\n")
        (results / f"kernel_table_{isa}.md").write_text(markdown(table, results))
        print(f"wrote {tables / f'{isa}.json'} and {results / f'kernel_table_{isa}.md'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
