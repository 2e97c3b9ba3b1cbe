"""``pinspect``: the device command line, one module per command group."""

from __future__ import annotations

import argparse

from service.cli import bundle, capture, daemon, inspect, kernels, registers, teach, version
from service.cli.version import EXTRAS
from service.core.cli_support import add_version_flag, run

__all__ = ["EXTRAS", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pinspect", description="pinspect device: in-hand pose and pin inspection")
    add_version_flag(parser)
    sub = parser.add_subparsers(metavar="COMMAND")
    for group in (version, daemon, inspect, registers, teach, capture, kernels, bundle):
        group.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv, EXTRAS)
