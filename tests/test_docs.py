"""The README and docs/ say what the code and the results files say: docs/options.md's table is
generated from qvla-compile's parser, --help shows a default for every option, the README's option
defaults and real-size figures are the generated table's and bench/results/real_latency.md's, the
README pictures the pipeline near its top and stays short with every link resolving (its prose
figures: tests/test_readme_figures.py)."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

from qvla_compiler.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


@pytest.fixture(scope="module")
def gen_options():
    spec = importlib.util.spec_from_file_location("qvla_tools_gen_options", REPO / "tools" / "gen_options.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_options_doc_is_the_generated_table(gen_options):
    doc = (REPO / "docs" / "options.md").read_text()
    assert gen_options.render(doc) == doc, "docs/options.md is stale: run python tools/gen_options.py"
    assert gen_options.main(["--check"]) == 0


def _help_entries(text: str) -> dict[str, str]:
    """--help's options section as {invocation: its help text, joined over its wrapped lines}."""
    entries, current = {}, None
    for line in text.split("options:", 1)[1].splitlines():
        if re.match(r"  -", line):
            current, _, rest = line.strip().partition("  ")
            entries[current] = rest.strip()
        elif current is not None and line.strip():
            entries[current] = (entries[current] + " " + line.strip()).strip()
    return entries


def test_compile_help_gives_every_option_a_help_and_its_default():
    entries = _help_entries(build_parser().format_help())
    assert len(entries) > 40
    for invocation, text in entries.items():
        assert text, invocation
        if not invocation.startswith("-h"):
            assert re.search(r"\(default: [^)]+", text), (invocation, text)


def test_demo_help_gives_every_option_a_help(capsys):
    from qvla_compiler.models import demo

    with pytest.raises(SystemExit):
        demo.main(["--help"])
    entries = _help_entries(capsys.readouterr().out)
    assert "--bits BITS" in entries and "--seed SEED" in entries
    assert all(entries.values()), entries


def test_readme_option_defaults_are_the_generated_ones(gen_options):
    generated = {row.split("`")[1].split()[0]: row.split(" | ")[1] for row in gen_options.table()[2:]}
    rows = [line for line in README.read_text().splitlines() if line.startswith("| `--")]
    assert len(rows) >= 8
    for row in rows:
        flag = row.split("`")[1].split()[0]
        assert row.split(" | ")[1] == generated[flag], row


REAL_SIZE_GRAPHS = {"pi0.5": "pi05-full-denoise", "pi0": "pi0-full-denoise", "SmolVLA": "smolvla-full-denoise",
                    "GR00T N1.5": "groot-full-denoise"}


def _section(md: str, graph: str) -> dict[str, list[str]] | None:
    """{variant: its row's cells} of one graph's section of a bench/results/real_latency*.md (None: absent)."""
    if f"\n## {graph}\n" not in md:
        return None
    section = md.split(f"\n## {graph}\n", 1)[1].split("\n## ", 1)[0]
    return {line.split(" | ")[0].lstrip("| "): [c.strip() for c in line.strip("|").split("|")]
            for line in section.splitlines() if line.startswith("| ") and not line.startswith("| variant")}


def real_size_rows() -> list[str]:
    """The README's real-size rows, from bench/results/real_latency.md (its first section per graph)."""
    md = (REPO / "bench" / "results" / "real_latency.md").read_text()
    rows = []
    for name, graph in REAL_SIZE_GRAPHS.items():
        cells = _section(md, graph)
        ratio = lambda variant, i: float(cells[variant][i].split()[0])  # noqa: E731
        ms = lambda i: cells["fp32"][i].split("(")[1].split()[0]  # noqa: E731
        ratios = lambda v: f"{ratio(v, 1):.2f}x / {ratio(v, 2):.2f}x"  # noqa: E731
        mb = lambda variant, i: f"{float(cells[variant][i]):.0f} MB"  # noqa: E731
        rows.append(f"| {name} | {mb('fp32', 3)} | {ms(1)} / {ms(2)} ms | {ratios('qvla-w4a8')} | "
                    f"{ratios('ort-int4-b128')} | {ratios('ort-static-w8a8')} | "
                    f"{mb('qvla-w4a8', 3)}, {mb('qvla-w4a8', 4)} ({mb('fp32', 4)}) |")
    return rows


def test_readme_real_size_table_is_the_results_file():
    assert "\n".join(real_size_rows()) in README.read_text()


VNNI_VARIANTS = ("qvla-w4a8", "qvla-w4a8-no-fuse", "qvla-w4a8-all", "qvla-w4a8-all-vnni", "qvla-w4a8-memory", "ort-int4-b128")


def real_size_rows_vnni() -> list[str]:
    """The README's rows for the VNNI CPU, from bench/results/real_latency_vnni.md: each ratio at 1 / 2
    threads (their intervals: the results file); memory-first's session beside FP32's."""
    md = (REPO / "bench" / "results" / "real_latency_vnni.md").read_text()
    rows = []
    for name, graph in REAL_SIZE_GRAPHS.items():
        cells = _section(md, graph)
        if cells is None:
            continue
        ratio = lambda v, i: cells[v][i].split(" (")[0]  # noqa: E731  "0.588 [0.576, 0.624]"
        ms = lambda i: cells["fp32"][i].split("(")[1].split()[0]  # noqa: E731
        row = [name, f"{ms(1)} / {ms(2)} ms"]
        for v in VNNI_VARIANTS:
            if v not in cells:
                row.append("-")
                continue
            row.append(f"{ratio(v, 1).split()[0]}x / {ratio(v, 2).split()[0]}x" + (
                f", session {float(cells[v][4]):.0f} MB" if v == "qvla-w4a8-memory" else ""))
        row.append(f"{float(cells['fp32'][4]):.0f} MB")
        rows.append("| " + " | ".join(row) + " |")
    return rows


def test_readme_vnni_real_size_table_is_the_results_file():
    rows = real_size_rows_vnni()
    assert rows and "\n".join(rows) in README.read_text()


def test_readme_is_short_and_its_links_resolve():
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 300, len(lines)
    assert max(map(len, lines)) <= 200, max(lines, key=len)
    for doc in [README, *sorted((REPO / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" not in target:
                assert (doc.parent / target).exists(), (doc.name, target)


PIPELINE_STAGES = ("normalize", "roles", "reparameterize", "calibrate", "round + QDQ", "ATM / OHB", "lower", "fuse")


def test_readme_pictures_the_pipeline_near_the_top():
    """A plain-ASCII picture of at most 12 lines in the README's first 30, from model.onnx through the
    passes' stages in order to model.w4a8.onnx."""
    lines = README.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line == "```" and i + 1 < len(lines)
                 and lines[i + 1].startswith("model.onnx"))
    end = lines.index("```", start + 1)
    picture = lines[start + 1:end]
    assert end < 30 and len(picture) <= 12, (start, end)
    assert all(line.isascii() for line in picture), picture
    assert picture[0].startswith("model.onnx") and picture[-1].startswith("model.w4a8.onnx")
    positions = [next(i for i, line in enumerate(picture) if f"  {stage}  " in line) for stage in PIPELINE_STAGES]
    assert positions == sorted(positions), positions
