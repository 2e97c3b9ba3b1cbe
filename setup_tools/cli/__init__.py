"""``pinspect-setup``: the workstation command line, one module per command group."""

from __future__ import annotations

import argparse
import sys

from service.core.cli_support import add_version_flag, run
from setup_tools.cli import bundle, calibrate, commission, parts, segmentation, simulate
from setup_tools.cli.segmentation import axis_values_joined

# The workstation extras of pyproject.toml: extra -> {distribution: top-level module}; a command that
# imports a missing one is refused naming its extra (a device install has the command, not the packages).
EXTRAS = {
    "setup": {"trimesh": "trimesh", "cascadio": "cascadio", "moderngl": "moderngl", "scipy": "scipy", "tqdm": "tqdm",
              "cryptography": "cryptography", "onnxruntime": "onnxruntime", "matplotlib": "matplotlib"},
    "train": {"torch": "torch", "onnx": "onnx"},
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pinspect-setup", description="pinspect workstation tools")
    add_version_flag(parser)
    sub = parser.add_subparsers(metavar="COMMAND")
    for group in (parts, simulate, calibrate, segmentation, bundle, commission):
        group.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), axis_values_joined(sys.argv[1:] if argv is None else argv), EXTRAS)
