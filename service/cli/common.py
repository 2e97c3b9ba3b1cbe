"""What several command groups share: the device config option, pymodbus kept quiet, a group that needs an action."""

from __future__ import annotations

import argparse
import logging
import sys

from service.core.errors import UserError
from service.daemon.config import DEFAULT_PATH


def add_config_flag(parser: argparse.ArgumentParser | argparse._MutuallyExclusiveGroup) -> None:
    parser.add_argument("--config", default=str(DEFAULT_PATH), help=f"device config YAML (default {DEFAULT_PATH})")


def quiet_pymodbus() -> None:
    """pymodbus' own connect warnings repeat the one-line error a Modbus client command ends with."""
    logging.getLogger("pymodbus").setLevel(logging.ERROR)


def needs_action(group: argparse.ArgumentParser, actions) -> None:
    """``pinspect GROUP`` without an action: the group's own help and a one-line error (not the top-level help)."""
    def usage(args):
        group.print_help(sys.stderr)
        raise UserError(f"{group.prog}: give an action: {', '.join(actions.choices)}")

    group.set_defaults(func=usage)
