"""Which ONNX Runtime CPU kernel a quantized linear lowers to, from timings measured per CPU class.

`choose_kernel(m, k, n, weight_bits, act_bits, table)` -> KernelChoice(form, reason), form one of
FORMS. The table is the *deployment* CPU class's (`--cpu`), shipped as data
(qvla_compiler/data/kernel_tables/<class>.json, written by `python -m bench.kernel_table`), so one command
chooses alike on every build machine; only `auto` reads the build machine's class (core/cpu.py).
A choice is the kernel only: which linears are quantized, their codes and scales stay the layout's
("float" runs the same dequantized numbers as a float MatMul). Lookup: the measured cell of the
same weight bits nearest in (log2 M, log2 K, log2 N) (Euclidean; ties to the smaller M, then K,
N); the conservative form (today's lowering, the `generic` rule) is kept unless another candidate
is more than MARGIN faster on that cell, in the median and in every run (the ranges apart).
Unknown rows (m None), `generic`, and a class without a table (amx, arm: the generic rule, said in
the reason) give the conservative form.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import json
import math
import platform
from collections.abc import Collection, Iterable

from qvla_compiler.core import cpu
from qvla_compiler.core.errors import QvlaInputError

FORMS = ("matmul_integer_to_float", "int4_cast", "matmul_nbits", "float")
CLASSES = ("generic", "avx2", "avx512", "vnni", "amx", "arm")
MARGIN = 0.05  # another form must be this much faster (relative) than the conservative one to be chosen
# The table's keys beyond the forms: the same kernel behind the static activation QuantizeLinear ->
# DequantizeLinear that a static-A8 linear keeps when it does not run MatMulIntegerToFloat.
TABLE_KEYS = ("matmul_integer_to_float", "int4_cast", "matmul_nbits", "qdq_matmul_nbits", "qdq_float")
# MLAS's AVX-512 "core" kernels need all of these (its platform dispatch)
_AVX512_CORE = {"avx512f", "avx512bw", "avx512dq", "avx512vl"}


@dataclasses.dataclass(frozen=True)
class KernelChoice:
    form: str
    reason: str


@dataclasses.dataclass(frozen=True)
class KernelTable:
    name: str  # the class asked for
    isa: str  # the class whose measurements these are: "generic" = none (the conservative rule)
    cells: tuple[dict, ...] = ()  # {"M", "K", "N", "bits", "ratios": {key: {"ratio", "range"}}}
    note: str = ""  # a fallback or `auto`, said in every reason
    source: str = ""

    @classmethod
    def from_json(cls, data: dict, name: str | None = None) -> KernelTable:
        return cls(name or data["isa"], data["isa"], tuple(data.get("cells", ())), source=data.get("source", ""))


def host_class(flags: Iterable[str] | None = None) -> str:
    """The CPU class of this machine (or of x86 `flags`), as ORT's MLAS dispatches its kernels."""
    if flags is None and platform.machine().lower() in ("aarch64", "arm64"):
        return "arm"
    if flags is None and not cpu.is_x86():
        return "generic"
    have = set(cpu.cpu_flags() if flags is None else flags)
    if "amx_int8" in have:
        return "amx"
    if have & {"avx512_vnni", "avx_vnni"}:
        return "vnni"
    if _AVX512_CORE <= have:
        return "avx512"
    return "avx2" if {"avx2", "fma"} <= have else "generic"


@functools.cache
def load_table(name: str) -> KernelTable:
    """The shipped table of class `name` (CLASSES, or "auto": this machine's class)."""
    note = ""
    if name == "auto":
        name, note = host_class(), "auto: the build machine's class"
    if name not in CLASSES:
        raise QvlaInputError(f"kernel table must be one of auto, {', '.join(CLASSES)}, got {name!r}")
    path = importlib.resources.files("qvla_compiler") / "data" / "kernel_tables" / f"{name}.json"
    if not path.is_file():
        fallback = f"no {name} table measured: the generic rule"
        return KernelTable(name, "generic", note=f"{note}; {fallback}" if note else fallback)
    return dataclasses.replace(KernelTable.from_json(json.loads(path.read_text()), name), note=note)


def conservative_form(weight_bits: int, act_bits: int | None, blocked: bool = False) -> str:
    """Today's lowering (passes/lower_ort_cpu.py, --prefer speed): an integer kernel wherever the
    layout quantizes."""
    return candidate_forms(weight_bits, act_bits, blocked)[0][0]


def candidate_forms(weight_bits: int, act_bits: int | None, blocked: bool) -> list[tuple[str, str]]:
    """(form, the table key that times it), the conservative form first, float last."""
    if weight_bits not in (4, 8) or act_bits not in (None, 4, 8):
        raise QvlaInputError(f"no ORT CPU kernel for W{weight_bits}A{act_bits or 16}")
    if act_bits == 4 and blocked:
        raise QvlaInputError("A4 with blocked weights has no ORT CPU integer kernel")
    if act_bits is None or blocked:  # MatMulNBits reads the float input (a blocked A8: today's lowering)
        return [("matmul_nbits", "matmul_nbits"), ("float", "float" if act_bits is None else "qdq_float")]
    integer = "int4_cast" if weight_bits == 4 else "matmul_integer_to_float"
    return [(integer, integer), ("matmul_nbits", "qdq_matmul_nbits"), ("float", "qdq_float")]


def nearest_cell(table: KernelTable, m: int, k: int, n: int, weight_bits: int) -> dict | None:
    """The measured cell of `weight_bits` nearest (m, k, n) in log2 space; ties to the smaller M, K, N."""
    def key(c):
        d = sum((math.log2(a) - math.log2(c[x])) ** 2 for a, x in ((m, "M"), (k, "K"), (n, "N")))
        return round(d, 9), c["M"], c["K"], c["N"]

    return min((c for c in table.cells if c["bits"] == weight_bits), key=key, default=None)


def cell_timing(cell: dict, key: str) -> tuple[float, float, float] | None:
    """(ratio, lowest, highest run) of `key` on `cell`; None where it is unknown."""
    if key == "float":
        return 1.0, 1.0, 1.0  # the float32 MatMul every ratio is measured against
    entry = cell.get("ratios", {}).get(key) or {}
    if entry.get("ratio") is None:
        return None
    lo, hi = entry.get("range") or (entry["ratio"], entry["ratio"])
    return float(entry["ratio"]), float(lo), float(hi)


def choose_kernel(m: int | None, k: int, n: int, weight_bits: int, act_bits: int | None, table: KernelTable,
                  *, blocked: bool = False, exclude: Collection[str] = ()) -> KernelChoice:
    """The kernel for one linear x (M, K) @ W (K, N) with `weight_bits` weights and `act_bits`
    static activations (None: weight-only); `blocked`: the weight scales are per block of K (no
    MatMulIntegerToFloat). `m`: its rows per call (None: unknown). `exclude`: forms not to choose
    ("float" where the weights' bytes are the point; "matmul_nbits" for a static-A8 linear where its
    per-block re-quantization of the static-grid input is unwanted); never the conservative one."""
    if min(k, n) < 1 or (m is not None and m < 1):
        raise QvlaInputError(f"a linear's M, K, N must be >= 1, got {m}, {k}, {n}")
    candidates = candidate_forms(weight_bits, act_bits, blocked)
    today = candidates[0][0]
    if today in exclude or set(exclude) - set(FORMS):
        raise QvlaInputError(f"exclude must name forms other than {today}, got {sorted(exclude)}")
    candidates = [c for c in candidates if c[0] not in exclude]
    label = f"{table.name} table" + (f" ({table.note})" if table.note else "")
    if table.isa == "generic":
        return KernelChoice(today, f"{label}: {today}, the integer kernel wherever the layout quantizes")
    if m is None:
        return KernelChoice(today, f"{label}: rows unknown: {today} (the generic rule)")
    cell = nearest_cell(table, m, k, n, weight_bits)
    if cell is None:
        return KernelChoice(today, f"{label}: no W{weight_bits} cell: {today} (the generic rule)")
    timings = {form: cell_timing(cell, key) for form, key in candidates}
    known = [(t[0], i, form) for i, (form, t) in enumerate(timings.items()) if t is not None]
    _, _, best = min(known) if known else (None, 0, today)
    form, now, new = today, timings[today], timings[best]
    if best != today and now is not None and new[0] < (1 - MARGIN) * now[0] and new[2] < now[1]:
        form = best
    where = f"M={cell['M']} K={cell['K']} N={cell['N']} W{weight_bits}"
    if (m, k, n) != (cell["M"], cell["K"], cell["N"]):
        where += f" (nearest to M={m} K={k} N={n})"
    timed = ", ".join(f"{f} {t[0]:.2f}x" if t is not None else f"{f} unknown" for f, t in timings.items())
    a4 = ", A4 timed as A8" if act_bits == 4 else ""
    return KernelChoice(form, f"{label}: {where}{a4}: {timed} -> {form}")
