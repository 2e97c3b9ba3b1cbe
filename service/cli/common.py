"""What several command groups share: the device config option."""

from __future__ import annotations

import argparse

from service.daemon.config import DEFAULT_PATH


def add_config_flag(parser: argparse.ArgumentParser | argparse._MutuallyExclusiveGroup) -> None:
    parser.add_argument("--config", default=str(DEFAULT_PATH), help=f"device config YAML (default {DEFAULT_PATH})")
