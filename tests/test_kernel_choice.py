"""qvla_compiler/core/kernel_choice.py: the shipped tables, the nearest-shape lookup, the fallbacks,
the generic rule (today's lowering) and the deterministic choice; bench/kernel_table.py's note."""

import json
from pathlib import Path

import numpy as np
import pytest

from qvla_compiler.core import kernel_choice as kc
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.kernel_choice import FORMS, KernelTable, choose_kernel, conservative_form, load_table, nearest_cell

REPO = Path(__file__).resolve().parents[1]
TABLES = REPO / "qvla_compiler" / "data" / "kernel_tables"
SCHEMES = [(8, 8, False), (4, 8, False), (4, 4, False), (8, None, False), (4, None, False), (4, 8, True), (8, 8, True)]


def _cell(m, k, n, bits, **ratios):
    """A table cell; a ratio r, or (r, lowest run, highest run)."""
    spans = {key: r if isinstance(r, tuple) else (r, r, r) for key, r in ratios.items()}
    return {"M": m, "K": k, "N": n, "bits": bits, "ratios": {key: {"ratio": r, "range": [lo, hi]} for key, (r, lo, hi) in spans.items()}}


def _table(*cells, name="test"):
    return KernelTable(name, name, cells)


def test_generic_is_todays_integer_kernel_for_every_linear():
    generic = load_table("generic")
    assert generic.isa == "generic" and not generic.cells
    for bits, act, blocked in SCHEMES:
        for m in (None, 1, 50, 4096):
            choice = choose_kernel(m, 1024, 4096, bits, act, generic, blocked=blocked)
            assert choice.form == conservative_form(bits, act, blocked) != "float"
            assert choice.reason.startswith("generic table")


@pytest.mark.parametrize("bits,act_bits,block", [(8, 8, 0), (4, 8, 0), (4, 4, 0), (8, None, 0), (4, None, 0), (4, 8, 32)])
def test_conservative_form_is_what_the_lowering_emits(bits, act_bits, block):
    from ir_testing import linear_graph, op_types

    from qvla_compiler.core.quant_math import quantize_weight
    from qvla_compiler.passes.insert_qdq import InsertQdqPass, LinearQuantPlan
    from qvla_compiler.passes.lower_ort_cpu import LowerOrtCpuPass

    model, layers = linear_graph(opset=21)
    w = layers[0].weight.const_value.numpy()
    InsertQdqPass([LinearQuantPlan(layers[0], quantize_weight(w, bits, block), 0.05 if act_bits else None, act_bits)])(model)
    LowerOrtCpuPass()(model)  # --prefer speed
    ops = op_types(model)
    emitted = ("matmul_nbits" if "MatMulNBits" in ops else "int4_cast" if "Cast" in ops else "matmul_integer_to_float")
    assert conservative_form(bits, act_bits, blocked=block > 0) == emitted


def test_classes_without_a_table_fall_back_to_generic_and_say_so():
    for name in ("amx", "arm"):
        if (TABLES / f"{name}.json").is_file():
            continue
        table = load_table(name)
        assert table.isa == "generic" and table.name == name
        choice = choose_kernel(50, 1024, 4096, 4, 8, table)
        assert choice.form == "int4_cast"
        assert choice.reason.startswith(f"{name} table (no {name} table measured: the generic rule)")
    with pytest.raises(QvlaInputError):
        load_table("sse2")


def test_auto_is_the_build_machines_class(monkeypatch):
    monkeypatch.setattr(kc, "host_class", lambda flags=None: "amx")
    load_table.cache_clear()
    try:
        table = load_table("auto")
        assert table.name == "amx" and "auto" in table.note
        assert "auto: the build machine's class" in choose_kernel(1, 256, 256, 8, 8, table).reason
    finally:
        load_table.cache_clear()


@pytest.mark.parametrize("flags,expected", [({"avx2", "fma", "amx_int8", "avx512_vnni"}, "amx"),
                                            ({"avx2", "fma", "avx_vnni"}, "vnni"),
                                            ({"avx2", "fma", "avx512f", "avx512bw", "avx512dq", "avx512vl", "avx512_vnni"}, "vnni"),
                                            ({"avx2", "fma", "avx512f", "avx512bw", "avx512dq", "avx512vl"}, "avx512"),
                                            ({"avx2", "fma", "avx512f"}, "avx2"),
                                            ({"avx", "sse4_2"}, "generic")])
def test_host_class_follows_mlas_dispatch(flags, expected):
    assert kc.host_class(flags) == expected


def test_nearest_shape_is_log_distance_with_ties_to_the_smaller_shape():
    cells = [_cell(m, 1024, 4096, 4, int4_cast=0.5) for m in (1, 8, 32, 256)] + [_cell(50, 1024, 4096, 8, int4_cast=0.5)]
    table = _table(*cells)
    assert nearest_cell(table, 20, 1024, 4096, 4)["M"] == 32  # log2 20 = 4.32: 0.68 from 32, 1.32 from 8
    assert nearest_cell(table, 16, 1024, 4096, 4)["M"] == 8  # log2 16 is 1 from both 8 and 32: the smaller
    assert nearest_cell(table, 50, 1024, 4096, 4)["M"] == 32  # the 8-bit cell at M=50 is not a 4-bit cell
    assert nearest_cell(table, 50, 1024, 4096, 8)["M"] == 50
    assert nearest_cell(table, 5000, 64, 64, 4)["M"] == 256  # far outside the grid: still the nearest
    assert nearest_cell(_table(), 1, 1, 1, 4) is None
    shapes = _table(_cell(1, 1024, 1024, 4), _cell(1, 4096, 4096, 4), _cell(1, 1024, 4096, 4), _cell(1, 4096, 1024, 4))
    # (2048, 2048) is sqrt(2) from each in log2 (K, N): K, then N break the tie
    assert (nearest_cell(shapes, 1, 2048, 2048, 4)["K"], nearest_cell(shapes, 1, 2048, 2048, 4)["N"]) == (1024, 1024)


def test_choice_keeps_todays_form_unless_another_is_clearly_faster():
    def form(**ratios):
        return choose_kernel(50, 1024, 4096, 4, 8, _table(_cell(50, 1024, 4096, 4, **ratios))).form

    assert form(int4_cast=0.52, qdq_matmul_nbits=0.50, qdq_float=1.1) == "int4_cast"  # within MARGIN: kept
    assert form(int4_cast=0.52, qdq_matmul_nbits=0.40, qdq_float=1.1) == "matmul_nbits"
    # faster in the median, not in every run (the ranges overlap): within the noise, kept
    assert form(int4_cast=(0.52, 0.45, 0.60), qdq_matmul_nbits=(0.40, 0.38, 0.50), qdq_float=1.1) == "int4_cast"
    assert form(int4_cast=(0.52, 0.51, 0.60), qdq_matmul_nbits=(0.40, 0.38, 0.50), qdq_float=1.1) == "matmul_nbits"
    assert form(int4_cast=1.20, qdq_matmul_nbits=1.30, qdq_float=1.02) == "float"
    assert form(int4_cast=1.00, qdq_matmul_nbits=0.50, qdq_float=0.50) == "matmul_nbits"  # a tie: candidate order
    assert form(int4_cast=None, qdq_matmul_nbits=0.3, qdq_float=0.9) == "int4_cast"  # today's unknown: no evidence to leave it
    assert form(qdq_matmul_nbits=0.3) == "int4_cast"  # a cell without today's form (unknown) alike
    table = _table(_cell(50, 1024, 4096, 4, int4_cast=1.2, qdq_matmul_nbits=1.3, qdq_float=1.02))
    assert choose_kernel(50, 1024, 4096, 4, 8, table, exclude={"float"}).form == "int4_cast"
    nbits = _table(_cell(50, 1024, 4096, 4, int4_cast=0.52, qdq_matmul_nbits=0.40, qdq_float=1.1))
    assert choose_kernel(50, 1024, 4096, 4, 8, nbits, exclude={"matmul_nbits"}).form == "int4_cast"
    for bad in ({"int4_cast"}, {"fp8"}):  # the conservative form, or no form
        with pytest.raises(QvlaInputError):
            choose_kernel(50, 1024, 4096, 4, 8, nbits, exclude=bad)


def test_weight_only_float_is_the_baseline_and_a4_reads_the_a8_timings():
    table = _table(_cell(1, 1024, 1024, 8, matmul_integer_to_float=0.3, matmul_nbits=1.5, qdq_matmul_nbits=1.6, qdq_float=1.1))
    weight_only = choose_kernel(1, 1024, 1024, 8, None, table)
    assert weight_only.form == "float" and "float 1.00x" in weight_only.reason
    assert choose_kernel(1, 1024, 1024, 8, None, table, exclude={"float"}).form == "matmul_nbits"
    a4 = choose_kernel(1, 1024, 1024, 8, 4, table)
    assert a4.form == "matmul_integer_to_float" and "A4 timed as A8" in a4.reason
    blocked = choose_kernel(1, 1024, 1024, 8, 8, table, blocked=True)  # no MatMulIntegerToFloat: per-block scales
    assert blocked.form == "float" and blocked.reason.endswith("matmul_nbits 1.50x, float 1.10x -> float")
    assert choose_kernel(1, 1024, 1024, 8, 8, table, blocked=True, exclude={"float"}).form == "matmul_nbits"
    with pytest.raises(QvlaInputError):
        choose_kernel(1, 1024, 1024, 4, 4, table, blocked=True)
    with pytest.raises(QvlaInputError):
        choose_kernel(0, 1024, 1024, 4, 8, table)
    with pytest.raises(QvlaInputError):
        choose_kernel(1, 1024, 1024, 2, 8, table)


def test_unknown_rows_and_the_reason_a_report_prints():
    table = _table(_cell(50, 1024, 4096, 4, int4_cast=0.52, qdq_matmul_nbits=0.41, qdq_float=1.02), name="vnni")
    unknown = choose_kernel(None, 1024, 4096, 4, 8, table)
    assert unknown == kc.KernelChoice("int4_cast", "vnni table: rows unknown: int4_cast (the generic rule)")
    near = choose_kernel(60, 1024, 3072, 4, 8, table)
    assert near.reason == ("vnni table: M=50 K=1024 N=4096 W4 (nearest to M=60 K=1024 N=3072): int4_cast 0.52x, "
                           "matmul_nbits 0.41x, float 1.02x -> matmul_nbits")
    assert near == choose_kernel(60, 1024, 3072, 4, 8, table)  # a function of its arguments only
    assert choose_kernel(60, 1024, 3072, 8, 8, table).reason == "vnni table: no W8 cell: matmul_integer_to_float (the generic rule)"


SHIPPED = sorted(p.stem for p in TABLES.glob("*.json"))


def test_the_measured_tables_are_shipped():
    assert {"generic", "vnni", "avx2"} <= set(SHIPPED)


@pytest.mark.parametrize("name", [n for n in SHIPPED if n != "generic"])
def test_shipped_table_is_complete_and_records_its_provenance(name):
    data = json.loads((TABLES / f"{name}.json").read_text())
    assert data["isa"] == name and data["command"].startswith("python -m bench.kernel_table")
    assert data["onnxruntime"] and data["source"] and data["cpu"]["model"] and data["protocol"]
    table = load_table(name)
    shapes = {(c["M"], c["K"], c["N"]) for c in table.cells}
    assert {1, 8, 50, 256, 1024} <= {m for m, _, _ in shapes}
    for c in table.cells:
        integer = "int4_cast" if c["bits"] == 4 else "matmul_integer_to_float"
        assert set(c["ratios"]) == {integer, "matmul_nbits", "qdq_matmul_nbits", "qdq_float"}
        for entry in c["ratios"].values():
            lo, hi = entry["range"]
            assert 0 < lo <= entry["ratio"] <= hi and np.isfinite(hi)
        for bits, act in ((c["bits"], 8), (c["bits"], None)):
            assert choose_kernel(c["M"], c["K"], c["N"], bits, act, table).form in FORMS


@pytest.mark.parametrize("name", [n for n in SHIPPED if n != "generic"])
def test_results_note_is_the_scripts_markdown_of_the_shipped_table(name):
    from bench.kernel_table import markdown

    note = REPO / "bench" / "results" / f"kernel_table_{name}.md"
    expected = markdown(json.loads((TABLES / f"{name}.json").read_text()), REPO / "bench" / "results")
    assert note.read_text() == expected, "python -m bench.kernel_table --notes-only rewrites the notes"
