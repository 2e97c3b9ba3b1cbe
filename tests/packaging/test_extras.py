"""The extras tables of the two command lines say what pyproject.toml says, and `make test` runs in an
environment that has every extra it asked for (so the importorskip tests run there, never skip)."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re

import pytest
import tomllib
from conftest import REPO

from service.cli import EXTRAS as DEVICE_EXTRAS
from setup_tools.cli import EXTRAS as SETUP_EXTRAS

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def _name(requirement: str) -> str:
    return re.match(r"[A-Za-z0-9._-]+", requirement).group(0).lower()


@pytest.mark.parametrize("table", [DEVICE_EXTRAS, SETUP_EXTRAS], ids=["pinspect", "pinspect-setup"])
def test_each_extra_names_the_distributions_of_pyproject_and_their_top_level_modules(table):
    owners = importlib.metadata.packages_distributions()  # module -> distributions, in this (full) environment
    for extra, modules in table.items():
        assert sorted(d.lower() for d in modules) == sorted(map(_name, PYPROJECT[extra])), extra
        for distribution, module in modules.items():
            assert distribution.lower() in {d.lower() for d in owners.get(module, ())}, (extra, distribution, module)


def test_every_extra_but_dev_belongs_to_a_command_line():
    assert set(DEVICE_EXTRAS) | set(SETUP_EXTRAS) | {"dev"} == set(PYPROJECT)
    assert not set(DEVICE_EXTRAS) & set(SETUP_EXTRAS)


def test_make_test_has_every_extra_it_installed():
    """`make test` passes its EXTRAS as PINSPECT_EXTRAS: a lost one would turn importorskip tests into skips."""
    wanted = [e for e in os.environ.get("PINSPECT_EXTRAS", "").split(",") if e]
    if not wanted:
        pytest.skip("PINSPECT_EXTRAS unset: not run by `make test`")
    tables = {**DEVICE_EXTRAS, **SETUP_EXTRAS}
    missing = [f"{extra}: {module}" for extra in wanted if extra in tables
               for module in tables[extra].values() if importlib.util.find_spec(module) is None]
    assert not missing, missing
