"""How every command refuses bad input: one line on stderr, `error: <what> — valid: <what is valid>`, exit status 2,
before anything is written. A traceback is for bugs, and only with `--debug` or VLA_DEBUG=1.

It lives in `suites`, the one room every command's room may import without an arrow pointing the wrong way: `suites`
imports no other room, `models` already imports `suites` (demonstrations) and `bench` imports everything. `decoders`
has no command and needs none of this: its errors are ValueError/KeyError messages "...; valid: ...", which
`refusal` renders in this format.

Use: `@command` on a `main(argv) -> int`; `Parser` instead of argparse.ArgumentParser (its own errors and the range
types below become refusals); `with refusing():` around the checks made before any work, so that a KeyError,
ValueError or FileNotFoundError raised there is bad input, while the same error raised later is a bug.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import os
import re
import sys
from pathlib import Path

BAD_INPUT = (KeyError, ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError)


class Refused(ValueError):
    """Bad input found before any work: what is wrong and what is valid (a ValueError, so library callers that
    catch ValueError keep working)."""

    def __init__(self, what: str, valid: str):
        super().__init__(f"{what}; valid: {valid}")
        self.what, self.valid = what, valid


def refusal(e: BaseException, prefix: str = "") -> Refused:
    """An exception whose message follows the project's "<what>; valid: <valid>" rule, as a Refused."""
    if isinstance(e, Refused):
        what, valid = e.what, e.valid
    else:
        # KeyError's str() adds quotes; SystemExit carries its message in .code
        msg = e.code if isinstance(e, SystemExit) else (e.args[0] if e.args else str(e))
        what, sep, valid = str(msg).partition("; valid: ")
        if not sep:
            what, valid = str(msg), "see --help"
    return Refused(prefix + what, valid)


@contextlib.contextmanager
def refusing(prefix: str = ""):
    """The checks inside run before any work: the errors they raise are the user's input, not a bug."""
    try:
        yield
    except BAD_INPUT as e:
        raise refusal(e, prefix) from e


def one_line(text: str) -> str:
    return " ".join(str(text).split())


def debug_wanted(argv) -> bool:
    return "--debug" in argv or os.environ.get("VLA_DEBUG", "") not in ("", "0")


def command(main):
    """main(argv) -> int becomes a command: a refusal prints one line and returns 2; an unexpected exception (a bug)
    prints one line and returns 1, or raises with its traceback under --debug / VLA_DEBUG=1. A SystemExit with a
    message is how older code refuses: it is a refusal too."""
    @functools.wraps(main)
    def wrapper(argv=None) -> int:
        argv = list(sys.argv[1:] if argv is None else argv)
        try:
            return main(argv) or 0
        except Refused as e:
            return _refuse(e)
        except SystemExit as e:
            if isinstance(e.code, str):
                return _refuse(refusal(e))
            raise
        except Exception as e:  # noqa: BLE001  (anything else is a bug: say so in one line unless debugging)
            if debug_wanted(argv):
                raise
            print(f"error: internal error, not bad input: {type(e).__name__}: {one_line(e)} (rerun with --debug "
                  "or VLA_DEBUG=1 for the traceback, and report it)", file=sys.stderr)
            return 1
    return wrapper


def _refuse(e: Refused) -> int:
    what = one_line(e.what).removeprefix("error: ")
    print(f"error: {what} — valid: {one_line(e.valid)}", file=sys.stderr)
    return 2


class Parser(argparse.ArgumentParser):
    """argparse with the refusal format: its usage errors (unknown flag, bad choice, a range type's refusal) are one
    line, and every command has --debug."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.add_argument("--debug", action="store_true",
                          help="on an unexpected error (a bug), show the traceback (or set VLA_DEBUG=1); bad input "
                               "is always refused in one line")

    def error(self, message):
        message = re.sub(r"^argument ([^:]+): ", r"\1 ", one_line(message))
        choice = re.match(r"^(\S+) invalid choice: (.*) \(choose from (.*)\)$", message)
        if choice:
            raise Refused(f"{choice[1]} {choice[2]} is not a choice", choice[3].replace("'", ""))
        typed = re.match(r"^(\S+) invalid (int|float) value: (.*)$", message)    # type=int / type=float
        if typed:
            raise Refused(f"{typed[1]} {typed[3]} is not {'an integer' if typed[2] == 'int' else 'a number'}",
                          "an integer" if typed[2] == "int" else "a number")
        if message.endswith("expected one argument"):
            raise Refused(message, "a value after the flag (one that starts with '-' goes as --flag=VALUE)")
        what, sep, valid = message.partition("; valid: ")
        raise Refused(what, valid if sep else "the options --help lists")


def _number(kind, lo=None, hi=None, lo_open=False, hi_open=False, note=""):
    """An argparse type: `kind` within [lo, hi] (open ends where asked), refusing with the range."""
    name = "an integer" if kind is int else "a number"
    bounds = [f"{'>' if lo_open else '>='} {lo}" if lo is not None else "",
              f"{'<' if hi_open else '<='} {hi}" if hi is not None else ""]
    valid = f"{name} {' and '.join(b for b in bounds if b)}{note}".strip()

    def parse(s: str):
        try:
            v = kind(s)
            if v != v:                        # nan passes every comparison below
                raise ValueError(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not {name}; valid: {valid}") from None
        below = lo is not None and (v <= lo if lo_open else v < lo)
        above = hi is not None and (v >= hi if hi_open else v > hi)
        if below or above:
            raise argparse.ArgumentTypeError(f"{s} is out of range; valid: {valid}")
        return v
    return parse


def int_at_least(lo: int, note: str = ""):
    return _number(int, lo=lo, note=note)


def number_in(lo=None, hi=None, lo_open=False, hi_open=False, note=""):
    return _number(float, lo, hi, lo_open, hi_open, note)


def output_path(flag: str, path, kind: str = "folder") -> Path:
    """An output that must not land on something of the other kind (a run folder over a file, a file over a
    folder); whether it may already exist is the command's rule."""
    p = Path(path)
    if kind == "folder" and p.exists() and not p.is_dir():
        raise Refused(f"{flag} {p} is a file", "a folder (new, or one this command wrote)")
    if kind == "file" and p.is_dir():
        raise Refused(f"{flag} {p} is a folder", "a file path")
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise Refused(f"{flag} {p}: {parent} is a file", "a path whose parents are folders")
    return p
