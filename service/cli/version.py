"""``pinspect version``: software and package versions on this device."""

from __future__ import annotations

import importlib.metadata
import platform

import cv2
import numpy as np

from service import __version__
from service.core.cli_support import Report, add_json_flag

# The device extras of pyproject.toml: extra -> {distribution: top-level module}. `pinspect version`
# reports them; a command that imports a missing one is refused naming its extra.
EXTRAS = {
    "device": {"pymodbus": "pymodbus", "pyserial": "serial", "cryptography": "cryptography", "aiohttp": "aiohttp",
               "prometheus_client": "prometheus_client", "numba": "numba"},
    "oak": {"depthai": "depthai"},
    "journald": {"systemd-python": "systemd"},
}


def _installed(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _version(args) -> Report:
    extras = {extra: {d: _installed(d) for d in modules} for extra, modules in EXTRAS.items()}
    data = {
        "version": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "extras": extras,
    }
    lines = [f"pinspect {__version__} (python {data['python']}, numpy {data['numpy']}, opencv {data['opencv']})"]
    lines += [f"  {extra}: " + ", ".join(f"{d} {v or 'not installed'}" for d, v in packages.items())
              for extra, packages in extras.items()]
    return Report(data, "\n".join(lines))


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    p = sub.add_parser("version", help="software and package versions on this device")
    add_json_flag(p)
    p.set_defaults(func=_version)
