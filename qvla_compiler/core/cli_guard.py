"""What every qvla command's main() does around its work: no user sees a traceback without asking.

- Bad input (QvlaInputError): one line `prog: error: <message>`, exit status 2.
- Usage errors of argparse: the same one line (`OneLineParser`, or `one_line_errors` on a parser
  built elsewhere), exit 2, instead of argparse's usage block.
- SIGTERM (a timeout, a cancelled CI job) and SIGINT (Ctrl-C): raised as exceptions in the main
  thread, so every `finally` of the work runs (temporary outputs beside the destination, staging
  folders); then the private folder of weight files (core.probes) is removed, one line is
  printed, and the process exits (SystemExit) with status 143 (SIGTERM) or 130 (SIGINT). A signal
  that arrives while ONNX Runtime runs is handled when that run returns.
- The machine's or the file system's refusal (a full disk, a file size limit, an I/O error, a
  read-only or unreadable path, a name too long): one line `prog: error: <OS message>: <path>`,
  exit 2, as bad input: nothing the program can fix.
- Third-party chatter (Python warnings from numpy/onnx/onnxscript, `logging` records of libraries
  with no handler of the caller's, ORT's default logger) is not printed: stderr holds the
  command's own lines only (with --debug warnings are shown).
- Any other exception: one line `prog: internal error: <Type>: <message> (run with --debug for the
  traceback)`, exit 1; with `--debug` the traceback is printed first.
- Before the work: the temporary folders that runs killed by SIGKILL left in TMPDIR are removed
  (core.leftovers; a live process's are kept).

Usage in a command's main():

    parser = build_parser()
    args = parse_args(parser, argv)          # one-line usage errors, adds --debug
    return run_guarded("qvla-x", lambda: run(args), debug=args.debug)
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import logging
import os
import signal
import sys
import threading
import traceback
import types
import warnings
from collections.abc import Callable, Iterator, Sequence

from qvla_compiler.core import leftovers
from qvla_compiler.core.errors import QvlaInputError

# OS errors that are the machine's state or the user's paths, not a defect of the program.
_ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EIO, errno.EROFS, errno.EACCES,
                                 errno.EPERM, errno.ENAMETOOLONG, errno.ELOOP, errno.EMFILE, errno.ENFILE, errno.ENXIO})

EXIT_INPUT = 2
EXIT_INTERNAL = 1
EXIT_SIGINT = 128 + signal.SIGINT  # 130
EXIT_SIGTERM = 128 + signal.SIGTERM  # 143
EXIT_SIGPIPE = 128 + signal.SIGPIPE  # 141


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr (exit 2), like every other bad input."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())}\n")


def one_line_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Give a parser built as a plain ArgumentParser OneLineParser's error()."""
    if not isinstance(parser, OneLineParser):
        parser.error = types.MethodType(OneLineParser.error, parser)
    return parser


def add_debug_option(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    if "--debug" not in parser._option_string_actions:
        parser.add_argument("--debug", action="store_true", help="print the traceback of an internal error")
    return parser


def parse_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> argparse.Namespace:
    """`parser.parse_args(argv)` with one-line usage errors and a --debug flag (args.debug)."""
    args = add_debug_option(one_line_errors(parser)).parse_args(None if argv is None else list(argv))
    if not hasattr(args, "debug"):
        args.debug = False
    return args


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM. A BaseException, like KeyboardInterrupt, so the
    `except Exception` of library code does not swallow it."""


def _raise_terminated(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def _signals_as_exceptions() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}
    for sig, handler in ((signal.SIGTERM, _raise_terminated), (signal.SIGINT, signal.default_int_handler)):
        if signal.getsignal(sig) is not signal.SIG_IGN:  # nohup'ed or backgrounded: keep ignoring it
            old[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """A second Ctrl-C or SIGTERM must not abort the cleanup of the first."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def remove_temporary_files() -> None:
    """Remove this process's temporary folders now instead of at exit (core.probes' weight files).
    Only for a command that is stopping: live models may still read weights from that folder."""
    from qvla_compiler.core import probes  # late: probes loads ONNX Runtime, which qvla-train never needs

    probes.remove_weight_folder()


def one_line(text, limit: int = 600) -> str:
    """`text` (an exception, a message) as one line of at most `limit` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _say(line: str) -> None:
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    print(line, file=sys.stderr, flush=True)


@contextlib.contextmanager
def _quiet_third_parties(debug: bool) -> Iterator[None]:
    """No warnings (unless debugging) and no library log records on stderr inside the block."""
    root = logging.getLogger()
    handler = None if root.handlers else logging.NullHandler()  # else logging's last resort prints WARNINGs
    if handler is not None:
        root.addHandler(handler)
    with contextlib.suppress(ImportError):
        from qvla_compiler.core.probes import silence_ort_default_logger  # late: as above

        silence_ort_default_logger()
    try:
        with warnings.catch_warnings():
            if not debug:
                warnings.simplefilter("ignore")
            yield
    finally:
        if handler is not None:
            root.removeHandler(handler)


def _os_message(exc: OSError) -> str:
    where = ": ".join(str(f) for f in (exc.filename, exc.filename2) if f)
    return f"{exc.strerror or exc}" + (f": {where}" if where else "")


def run_guarded(prog: str, body: Callable[[], int], *, debug: bool = False) -> int:
    """Run a command's body with the exit-status contract of the module docstring."""
    leftovers.sweep_tmpdir()
    try:
        with _signals_as_exceptions(), _quiet_third_parties(debug):
            return body()
    except BrokenPipeError:  # `qvla-compile --explain | head`: the reader is gone; say nothing, as SIGPIPE would
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_SIGPIPE
    except OSError as exc:
        if exc.errno not in _ENVIRONMENT_ERRNOS:
            return _internal_error(prog, exc, debug)
        if debug:
            traceback.print_exc()
        _say(f"{prog}: error: {one_line(_os_message(exc))}")
        return EXIT_INPUT
    except QvlaInputError as exc:
        if debug:
            traceback.print_exc()
        _say(f"{prog}: error: {one_line(exc)}")
        return EXIT_INPUT
    except (KeyboardInterrupt, Terminated) as exc:
        interrupted = isinstance(exc, KeyboardInterrupt)
        with _signals_ignored():
            remove_temporary_files()
            if debug:
                traceback.print_exc()
            _say(f"{prog}: {'interrupted (SIGINT)' if interrupted else 'terminated (SIGTERM)'}; temporary files removed")
        # A signal stops the process, not only this command: a caller running it in-process (qvla-demo,
        # the benchmark) must not carry on with its next step.
        raise SystemExit(EXIT_SIGINT if interrupted else EXIT_SIGTERM) from None
    except Exception as exc:
        return _internal_error(prog, exc, debug)


def _internal_error(prog: str, exc: BaseException, debug: bool) -> int:
    if debug:
        traceback.print_exc()
        _say(f"{prog}: internal error: {type(exc).__name__}: {one_line(exc) or '(no message)'}")
    else:
        _say(f"{prog}: internal error: {type(exc).__name__}: {one_line(exc) or '(no message)'} "
             "(run with --debug for the traceback)")
    return EXIT_INTERNAL
