"""What both command lines share: one JSON object with --json, one-line errors, exit codes.

A command function takes the parsed arguments and returns a ``Report``; the
runner prints it (text or JSON) and maps failures to exit codes:
0 success, 1 the command ran but its result is a failure (``Report.ok`` False),
2 a user mistake (``UserError``: bad file, option or name; argparse's own errors too), a file-system error,
or a missing extra (an optional package the command imports is not installed).
With ``--json`` a failure is also one JSON object on stdout: ``{"ok": false, "error": ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, field
from typing import Callable, Mapping

from service import __version__
from service.core.errors import UserError

# extra -> {distribution: its top-level module}; each command line passes the extras its commands import
Extras = Mapping[str, Mapping[str, str]]


@dataclass
class Report:
    data: dict
    text: str = ""
    ok: bool = True
    extra: dict = field(default_factory=dict)


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def add_version_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--version", action="version", version=f"{parser.prog} {__version__}")


def extra_needed(extra: str, what: str = "this command") -> UserError:
    """The one-line refusal when ``what`` needs an optional extra that is not installed."""
    return UserError(f"{what} needs the '{extra}' extra: pip install 'pinspect[{extra}]'")


def run(parser: argparse.ArgumentParser, argv: list[str] | None, extras: Extras) -> int:
    """Parse ``argv``, run the chosen command (``args.func``) and print its report.

    A ``ModuleNotFoundError`` for a module of ``extras`` becomes the one-line
    "needs the 'X' extra" error; any other missing module is a bug and keeps its traceback.
    """
    _one_line_usage_errors(parser, parser.prog)
    try:
        args = parser.parse_args(argv)
    except UserError as e:  # a bad option or argument: argparse's error, made one line
        return _fail(parser.prog, str(e), "--json" in (sys.argv[1:] if argv is None else argv))
    func: Callable | None = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    as_json = getattr(args, "json", False)
    extra_of = {module: extra for extra, modules in extras.items() for module in modules.values()}
    try:
        report = func(args)
    except UserError as e:
        return _fail(parser.prog, str(e), as_json)
    except ModuleNotFoundError as e:
        extra = extra_of.get((e.name or "").split(".")[0])
        if extra is None:
            raise
        return _fail(parser.prog, f"{extra_needed(extra)} (no module named {e.name!r})", as_json)
    except OSError as e:
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        return _fail(parser.prog, f"{where}{e.strerror or e}", as_json)
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    try:
        if as_json:
            print(json.dumps({"ok": report.ok, **report.data}), flush=True)
        elif report.text:
            print(report.text, flush=True)
    except BrokenPipeError:  # the reader went away (``| head``): the work is done, nothing left to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
    return 0 if report.ok else 1


def _one_line_usage_errors(parser: argparse.ArgumentParser, top_prog: str) -> None:
    """Make ``parser`` and its sub-commands raise ``UserError`` where argparse prints usage and exits."""
    where = parser.prog[len(top_prog):].strip()

    def error(message: str):
        raise UserError(f"{where}: {message}" if where else message)

    parser.error = error
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _one_line_usage_errors(sub, top_prog)


def _fail(prog: str, message: str, as_json: bool) -> int:
    """One line on stderr (and one JSON object on stdout with --json); exit status 2."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    if as_json:
        print(json.dumps({"ok": False, "error": message}))
    return 2
