"""Local "boxes" for the Ansible tests (tests/deploy/test_ansible_fleet.py): an inventory of staging roots
reached with ``connection: local``, each its own install, state folder, daemon and 127.0.0.1 ports; a
PLC per box that keeps triggering; ``ansible-playbook`` run for real and its recap read back.
"""

from __future__ import annotations

import asyncio
import copy
import os
import re
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import yaml
from daemon_support import free_port

from service.bundle.archive import read_bundle, write_bundle
from service.modbus.plc_sim import run_plc_sim

REPO = Path(__file__).parents[1]
ANSIBLE = REPO / "deploy" / "ansible"
_RECAP = re.compile(r"^(\S+)\s*:\s*ok=(\d+)\s+changed=(\d+)\s+unreachable=(\d+)\s+failed=(\d+)", re.M)


def ansible_playbook_command() -> str | None:
    """``ansible-playbook`` beside this Python (the dev extra installs it) or on PATH."""
    beside = Path(sys.executable).parent / "ansible-playbook"
    return str(beside) if beside.exists() else shutil.which("ansible-playbook")


@dataclass
class Box:
    """One cell's box: a staging root with its own ports."""

    name: str
    root: Path
    modbus_port: int
    web_port: int

    @property
    def state(self) -> Path:
        return self.root / "var/lib/pinspect"

    @property
    def python(self) -> Path:
        return self.root / "opt/pinspect/venv/bin/python"

    def pinspect(self, *args: str) -> subprocess.CompletedProcess:
        """The box's own `pinspect` (its staged venv) on its own config."""
        config = self.root / "etc/pinspect/pinspect.yaml"
        return subprocess.run([str(self.python), "-m", "service.cli", *args, "--config", str(config)], capture_output=True,
                              text=True, timeout=60, env=clean_env())


def make_boxes(folder: Path, names: tuple[str, ...]) -> list[Box]:
    return [Box(n, folder / n, free_port(), free_port()) for n in names]


def write_inventory(path: Path, boxes: list[Box], *, wheelhouses: Path, frames: Path, trusted_key: str,
                    plc_address: str) -> Path:
    """The boxes as one `pinspect` group of local hosts, configured the way a plant's inventory would be, and
    this machine as the Prometheus host (group pinspect_monitoring)."""
    hosts = {b.name: {"ansible_host": "127.0.0.1", "pinspect_destdir": str(b.root), "pinspect_modbus_port": b.modbus_port,
                      "pinspect_web_port": b.web_port} for b in boxes}
    group_vars = {
        "ansible_connection": "local",
        "ansible_python_interpreter": "{{ ansible_playbook_python }}",
        "pinspect_service_manager": "start-stop-daemon",
        "pinspect_wheelhouses": str(wheelhouses),
        "pinspect_modbus_host": "127.0.0.1",
        "pinspect_plc_addresses": [plc_address],
        "pinspect_camera": {"source": "replay", "path": str(frames), "loop": True},
        "pinspect_recipes": [{"number": 1, "part": "led5mm"}],
        "pinspect_trusted_keys": [trusted_key],
        "pinspect_config_extra": {"timeouts": {"grab_s": 5, "inspect_s": 20, "recipe_load_s": 120}},
        "pinspect_rollout_cycles": 4,
        "pinspect_rollout_timeout_s": 180,
    }
    local = {k: group_vars[k] for k in ("ansible_connection", "ansible_python_interpreter")}
    doc = {"pinspect": {"vars": group_vars, "hosts": hosts}, "pinspect_monitoring": {"hosts": {"prometheus": local}}}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def clean_env() -> dict[str, str]:
    """This environment without the tree on PYTHONPATH (the boxes run their installed wheel), this Python's
    folder first on PATH (install.sh's python3 must match the wheelhouse's cp311 wheels)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def playbook(inventory: Path, name: str, *extra: str, home: Path) -> subprocess.CompletedProcess:
    """Run deploy/ansible/NAME with ``ansible-playbook`` on the inventory; never raises on its exit status."""
    env = {**clean_env(), "ANSIBLE_HOME": str(home), "ANSIBLE_LOCAL_TEMP": str(home / "tmp"),
           "ANSIBLE_REMOTE_TEMP": str(home / "remote-tmp"), "ANSIBLE_NOCOLOR": "1", "ANSIBLE_FORCE_COLOR": "0",
           "ANSIBLE_RETRY_FILES_ENABLED": "0"}
    return subprocess.run([ansible_playbook_command(), "-i", str(inventory), str(ANSIBLE / name), *extra],
                          capture_output=True, text=True, timeout=900, env=env, cwd=ANSIBLE)


def recap(out: subprocess.CompletedProcess) -> dict[str, dict[str, int]]:
    """PLAY RECAP per host: ok, changed, unreachable, failed."""
    return {m[1]: dict(zip(("ok", "changed", "unreachable", "failed"), map(int, m.groups()[1:])))
            for m in _RECAP.finditer(out.stdout)}


def derived_bundle(src: Path, dst: Path, version: int, signing_key: bytes, *, allowed_deviation_mm: float | None = None) -> Path:
    """``src`` as another version, re-signed; ``allowed_deviation_mm`` mis-set on every pin makes a bundle
    that rejects good parts (a hole size typed wrong at the workstation)."""
    b = read_bundle(src)
    manifest = copy.deepcopy(b.manifest)
    manifest["part"]["version"] = version
    if allowed_deviation_mm is not None:
        for pin in manifest["pins"]:
            pin["allowed_deviation_mm"] = allowed_deviation_mm
    return write_bundle(dst, manifest, b.arrays, preview_png=b.preview_png, signing_key=signing_key)


class Plc(threading.Thread):
    """A cell's PLC: trigger handshakes one after another until ``stop``, loading recipe 1 first and again
    whenever the daemon answers without one (a box new to the part); a daemon that is down or restarting is
    tried again."""

    def __init__(self, port: int):
        super().__init__(daemon=True, name=f"plc-{port}")
        self.port, self.stopped, self.runs = port, threading.Event(), 0

    def run(self) -> None:
        load = True
        while not self.stopped.is_set():
            try:
                out = asyncio.run(run_plc_sim("127.0.0.1", self.port, cycles=5, recipe=1 if load else None, timeout_s=30))
                load = not out["ok"] or any(c.get("code_name") == "no_recipe" for c in out["cycles"])
                self.runs += 1
            except OSError:
                load = True
            self.stopped.wait(0.2)

    def stop(self) -> None:
        self.stopped.set()
        self.join(timeout=60)
