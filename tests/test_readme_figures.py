"""Every figure in the README's prose comes from the results file it cites or names its command.

A figure is a decimal number (0.669x, 1.8 s, 0.81) or a number with a unit (92 s, 20 minutes, 50%).
A sentence with figures that cites a results file (`bench/results/...`; a sentence citing none takes
its paragraph's) must find each figure in one of those files, as written or rounded to the figure's
decimals; a sentence citing none must name the command that makes its figures (a command in
backticks). The README's tables are checked row for row elsewhere: the benchmark tables in
tests/test_bench.py, the option defaults and the real-size rows in tests/test_docs.py.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"

CITATION = re.compile(r"bench/results/[\w./-]+\.(?:md|json)")
# a decimal number, or an integer with a unit; a list "22, 32, 51 s" gives each of its numbers the unit
FIGURE = re.compile(r"(?<![\w.=/])((?:\d[\d,]*(?:\.\d+)?, )*)(\d[\d,]*(?:\.\d+)?)"
                    r"(x\b|%|\s(?:s|ms|MB|MiB|GB|minutes)\b)?(?![\w.]*\.\d)")
# words a number names rather than measures after: versions, ids, options
NOT_FIGURES = ("Python ", "arXiv ", "opset ", "±")
DEFINITIONS = {"95%"}  # the confidence level of every interval: a definition, not a measurement
COMMAND = re.compile(r"`(?:python|qvla-|pytest|pip|\.ci/|taskset|/usr/bin/time)[^`]*`")


def prose_paragraphs(text: str) -> list[str]:
    """The README's paragraphs outside code blocks, tables and headings, code spans removed."""
    paragraphs, current, fenced = [], [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
            continue
        if fenced or line.startswith("|") or line.startswith("#") or not line.strip():
            if current:
                paragraphs.append(" ".join(current))
            current = []
            continue
        current.append(line.strip())
    if current:
        paragraphs.append(" ".join(current))
    return paragraphs


def sentences(paragraph: str) -> list[str]:
    return re.split(r"(?<=[.!?])\s+(?=[A-Z*`(\[])", paragraph)


def figures(sentence: str) -> list[tuple[str, str]]:
    """(number, unit) for each figure of the sentence, code spans and named numbers left out."""
    text = re.sub(r"`[^`]*`", "``", sentence)
    found = []
    for m in FIGURE.finditer(text):
        if any(text[: m.start()].endswith(word) for word in NOT_FIGURES):
            continue
        unit = (m.group(3) or "").strip()
        numbers = [n for n in m.group(1).split(", ") if n] + [m.group(2)]
        for number in numbers:
            if "." in number or unit:
                found.append((number, unit))
    return [f for f in found if f"{f[0]}{f[1]}" not in DEFINITIONS]


def numbers_in(path: Path) -> set[float]:
    """Every number a results file holds: JSON values (and numbers inside its strings), or the
    numbers of a Markdown file's text."""
    text = path.read_text()
    values: set[float] = set()

    def from_text(s: str) -> None:
        for n in re.findall(r"\d[\d,]*(?:\.\d+)?", s):
            try:
                values.add(float(n.replace(",", "")))
            except ValueError:
                pass

    if path.suffix == ".json":
        def walk(x):
            if isinstance(x, bool):
                return
            if isinstance(x, (int, float)):
                values.add(float(x))
            elif isinstance(x, str):
                from_text(x)
            elif isinstance(x, dict):
                for v in x.values():
                    walk(v)
            elif isinstance(x, list):
                for v in x:
                    walk(v)
        walk(json.loads(text))
    else:
        from_text(text)
    return values


def matches(number: str, unit: str, values: set[float]) -> bool:
    figure = float(number.replace(",", ""))
    decimals = len(number.split(".")[1]) if "." in number else 0
    scales = (1.0, 100.0) if unit == "%" else (1.0,)
    return any(round(v * k, decimals) == figure for v in values for k in scales)


def cited_figures() -> list[tuple[str, list[str], list[tuple[str, str]]]]:
    """(sentence, the results files it draws on, its figures) for every sentence with figures."""
    out = []
    for paragraph in prose_paragraphs(README.read_text()):
        paragraph_cites = CITATION.findall(paragraph)
        for sentence in sentences(paragraph):
            found = figures(sentence)
            if found:
                out.append((sentence, CITATION.findall(sentence) or paragraph_cites, found))
    return out


def test_the_readme_has_figures_to_check():
    checked = cited_figures()
    assert sum(len(f) for _, cites, f in checked if cites) >= 10, checked
    assert any("bench/results/scale_sweep.md" in cites for _, cites, _ in checked)


def test_every_results_file_the_readme_names_exists():
    for path in set(CITATION.findall(README.read_text())):
        assert (REPO / path).is_file(), path


@pytest.mark.parametrize("sentence,cites,found", cited_figures(), ids=lambda x: x[:40] if isinstance(x, str) else "")
def test_readme_figure_comes_from_its_results_file_or_names_its_command(sentence, cites, found):
    if not cites:
        assert COMMAND.search(sentence), f"figures {found} with no results file and no command: {sentence}"
        return
    values = set().union(*(numbers_in(REPO / path) for path in cites))
    missing = [f"{n}{u}" for n, u in found if not matches(n, u, values)]
    assert not missing, f"{missing} not in {cites}: {sentence}"


def test_figure_extraction():
    assert figures("runs at 0.669x / 0.745x FP32 at 1 / 2 threads") == [("0.669", "x"), ("0.745", "x")]
    assert figures("unrolled to 4, 8 and 16 steps (22, 32, 51 s), by `python -m bench.scale`") == [
        ("22", "s"), ("32", "s"), ("51", "s")]
    assert figures("50,044 nodes in 92 s, log-log slope 0.81") == [("92", "s"), ("0.81", "")]
    assert figures("the tests in 10-20 minutes on 2 cores, seeds 0-99") == [("20", "minutes")]
    assert figures("0.4.4 is the newest LeRobot for Python 3.11 (arXiv 2602.20309), 95% intervals") == []
    assert matches("1.8", "s", {1.761}) and matches("92", "s", {91.98}) and not matches("6.1", "", {6.36})
