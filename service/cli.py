"""``pinspect``: the device command line."""

from __future__ import annotations

import argparse
import importlib.metadata
import platform

import cv2
import numpy as np

from service import __version__
from service.cli_support import Report, add_json_flag, run

# Optional device packages (the `device` extra), reported by `pinspect version`.
_DEVICE_PACKAGES = ("pymodbus", "pyserial", "depthai", "systemd-python")


def _version(args) -> Report:
    packages = {}
    for name in _DEVICE_PACKAGES:
        try:
            packages[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            packages[name] = None
    data = {
        "version": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "device_packages": packages,
    }
    lines = [f"pinspect {__version__} (python {data['python']}, numpy {data['numpy']}, opencv {data['opencv']})"]
    lines += [f"  {k}: {v or 'not installed'}" for k, v in packages.items()]
    return Report(data, "\n".join(lines))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pinspect", description="pinspect device: in-hand pose and pin inspection")
    parser.add_argument("--version", action="version", version=f"pinspect {__version__}")
    sub = parser.add_subparsers(metavar="COMMAND")
    p = sub.add_parser("version", help="software and package versions on this device")
    add_json_flag(p)
    p.set_defaults(func=_version)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
