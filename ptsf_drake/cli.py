"""What the command-line programs share: argument types, the parser, the error exit."""

import argparse
import contextlib
import json
import math
import signal
import sys
import threading

from ptsf_drake.errors import PtsfError


def finite_float(text: str) -> float:
    """An argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return value


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= {low}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: a whole number >= 1."""
    return _int_at_least(text, 1)


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def nonnegative_int(text: str) -> int:
    """An argparse type: a whole number >= 0."""
    return _int_at_least(text, 0)


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    value = finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be in [0, 1]")
    return value


def write_json(path, data) -> None:
    """``data`` as indented JSON in ``path`` (a benchmark's ``--json``)."""
    with open(path, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")


class OneLineParser(argparse.ArgumentParser):
    """Reports a bad command line in one line (exit status 2), no usage dump."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def make_parser(prog: str, doc: str) -> OneLineParser:
    """A parser whose help is the module docstring ``doc``: its first paragraph
    as the description, the rest as the epilog."""
    paragraphs = doc.split("\n\n")
    return OneLineParser(
        prog=prog,
        description=paragraphs[0],
        epilog="\n\n".join(paragraphs[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def one_line(error: Exception) -> str:
    """The error's message on one line."""
    return " ".join(str(error).split())


@contextlib.contextmanager
def exit_on_error(parser: argparse.ArgumentParser):
    """Ends the program with exit status 2 and a one-line message on a
    ``PtsfError`` (bad input) or an ``OSError`` (an output that cannot be
    written), never a traceback."""
    try:
        yield
    except PtsfError as e:
        parser.exit(2, f"{parser.prog}: error: {one_line(e)}\n")
    except OSError as e:
        parser.exit(2, f"{parser.prog}: error: cannot write the output: {e}\n")


def stdin_is_terminal() -> bool:
    """Whether standard input is an interactive terminal: not ``/dev/null``, a
    pipe, a file, ``nohup``, a container without ``-i`` or a notebook's
    subprocess, whose end of input is no one's answer."""
    stream = sys.stdin
    try:
        return stream is not None and stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


@contextlib.contextmanager
def on_sigterm(callback):
    """Within the block, SIGTERM calls ``callback()`` (in the main thread,
    between two Python steps) instead of ending the process; the previous
    handler is restored after. Off the main thread (where Python cannot set
    a handler) the block runs unchanged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: callback())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
