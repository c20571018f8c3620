"""Every option of the qvla commands has a help text and shows its default in --help.

The parsers of the entry points (pyproject's [project.scripts]) are walked option by option: a help
text each, and for an option that takes a value and is not required a "(default: ...)" clause that
says the real default (numbers as parsed, a string verbatim or, for a path, its file name). A flag
(store_true, --x / --no-x) is off unless given; its help is enough. qvla-compile's parser
(DefaultsHelpFormatter) is read as it is."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from qvla_compiler import cli
from qvla_compiler.core.cli_guard import add_debug_option
from qvla_compiler.models import demo, export, train
from qvla_compiler.runtime import calibrate, evaluate

PARSERS = {"qvla-demo": demo.build_parser, "qvla-eval": evaluate.build_parser, "qvla-calib": calibrate.build_parser,
           "qvla-train": train.build_parser, "qvla-export": export.build_parser, "qvla-compile": cli.build_parser}
DEFAULT = re.compile(r"\(default: ([^)]+)\)")


def _options(parser: argparse.ArgumentParser):
    """(option, its help as --help renders it, the action) of every option but -h."""
    formatter = parser._get_formatter()
    for action in parser._actions:
        if action.option_strings and not isinstance(action, argparse._HelpAction):
            text = formatter._expand_help(action) if action.help else ""
            yield "/".join(action.option_strings), " ".join(text.split()), action


def _shows(default, text: str) -> bool:
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        return any(float(n) == default for n in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", text))
    if isinstance(default, (list, tuple)):
        return all(_shows(d, text) for d in default)
    if isinstance(default, (str, Path)) and default:
        return str(default) in text or (Path(default).name in text and "/" in str(default))
    return True  # None or "": a default in words ("the suite's", "none")


@pytest.mark.parametrize("prog", PARSERS)
def test_every_option_has_help_and_shows_its_default(prog):
    parser = add_debug_option(PARSERS[prog]())  # --debug: what parse_args adds at run time
    assert parser.prog == prog
    options = list(_options(parser))
    assert len(options) >= 6
    for option, text, action in options:
        assert text, f"{prog} {option}: no help"
        if action.nargs == 0 or action.required:
            continue
        shown = DEFAULT.search(text)
        assert shown, f"{prog} {option}: no (default: ...) in {text!r}"
        assert _shows(action.default, shown.group(1)), f"{prog} {option}: default {action.default!r}, help {text!r}"


def test_the_walk_fails_on_an_option_without_help_or_default():
    parser = argparse.ArgumentParser(prog="x")
    parser.add_argument("--bare", type=int, default=3)
    parser.add_argument("--wrong", type=int, default=3, help="a number (default: 4)")
    rows = {option: (text, action) for option, text, action in _options(parser)}
    assert rows["--bare"][0] == ""
    text, action = rows["--wrong"]
    assert not _shows(action.default, DEFAULT.search(text).group(1))


def test_demo_bits_are_the_compilers_and_checked_before_any_work(capsys):
    with pytest.raises(SystemExit) as exc:
        demo.main(["--bits", "w3a8"])
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err
    text = demo.build_parser().format_help()
    assert "--bits BITS" in text and "w4a16" in " ".join(text.split())
    assert "the bundled policy" in " ".join(export.build_parser().format_help().split())
