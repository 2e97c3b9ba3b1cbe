"""What both command lines share: one JSON object with --json, one-line errors, exit codes.

A command function takes the parsed arguments and returns a ``Report``; the
runner prints it (text or JSON) and maps failures to exit codes:
0 success, 1 the command ran but its result is a failure (``Report.ok`` False),
2 a user mistake (``UserError``: bad file, option or name) or a file-system error.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from typing import Callable

from service.errors import UserError


@dataclass
class Report:
    data: dict
    text: str = ""
    ok: bool = True
    extra: dict = field(default_factory=dict)


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def run(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse ``argv``, run the chosen command (``args.func``) and print its report."""
    args = parser.parse_args(argv)
    func: Callable | None = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        report = func(args)
    except UserError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"{parser.prog}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    if getattr(args, "json", False):
        print(json.dumps({"ok": report.ok, **report.data}))
    elif report.text:
        print(report.text)
    return 0 if report.ok else 1
