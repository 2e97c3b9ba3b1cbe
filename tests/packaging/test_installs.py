"""The wheel as users install it (non-editable, fresh venvs, the device one offline): what it holds,
what each install can do, and the one-line refusal where an extra is missing."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import zipfile

import pytest
from conftest import CACHE, REPO, checked, clean_env, no_network_prefix, sh, staged
from daemon_support import write_config

from service import __version__

STEP = REPO / "tests/data/two_lead_component.step"


def _one_line_error(out: subprocess.CompletedProcess, prog: str) -> str:
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert lines[0].startswith(f"{prog}: error: ")
    return lines[0][len(f"{prog}: error: "):]


def test_the_wheel_holds_the_network_its_split_and_card_and_one_version(wheel):
    assert wheel.name == f"pinspect-{__version__}-py3-none-any.whl"
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        metadata = z.read(f"pinspect-{__version__}.dist-info/METADATA").decode()
    for name in ("pin_segmenter.onnx", "split.json", "MODEL_CARD.md"):
        assert f"setup_tools/segmentation/{name}" in names
    assert not any(n.startswith("tests/") for n in names)
    assert f"\nVersion: {__version__}\n" in metadata and "\nLicense-Expression: LicenseRef-Proprietary\n" in metadata


def test_the_setup_install_segments_a_step_file_with_its_own_network(setup_bin, tmp_path):
    assert checked(setup_bin / "pinspect-setup", "--version").stdout.strip() == f"pinspect-setup {__version__}"
    out = checked(setup_bin / "pinspect-setup", "segment", STEP, "--out", tmp_path, "--json")
    seg = json.loads(out.stdout)
    assert seg["ok"] and seg["pin_count"] == 2
    assert seg["model"].startswith(str(CACHE / "venv-setup")), seg["model"]  # the wheel's copy, not the tree's


def test_a_bundle_built_by_the_setup_install_verifies_on_the_device_install(setup_bin, device_bin, tmp_path):
    bundle = tmp_path / "header.pinb"
    checked(setup_bin / "pinspect-setup", "build", "header_1x4", "-o", bundle, "--hole-diameter", "1.2", "--json")
    out = json.loads(checked(*staged(device_bin, "pinspect"), "bundle", "verify", bundle, "--json").stdout)
    assert out["ok"] and out["valid"] and out["part"] == "header_1x4"


def test_the_offline_device_install_has_the_device_extra_only(device_root, device_bin):
    assert checked(*staged(device_bin, "pinspect"), "--version").stdout.strip() == f"pinspect {__version__}"
    out = json.loads(checked(*staged(device_bin, "pinspect"), "version", "--json").stdout)
    assert out["version"] == __version__
    assert all(out["extras"]["device"].values()), out["extras"]
    assert out["extras"]["oak"] == {"depthai": None} and out["extras"]["journald"] == {"systemd-python": None}
    assert (device_root / "usr/local/bin/pinspect").is_symlink()


def test_the_staged_venv_names_the_boxs_prefix_not_the_staging_root(device_root, device_bin):
    """``install.sh --destdir`` stages what the box runs from /opt/pinspect: no script may point into
    the staging folder."""
    assert (device_bin / "pinspect").read_text().splitlines()[0] == "#!/opt/pinspect/venv/bin/python"
    for script in device_bin.iterdir():
        if script.is_file() and not script.is_symlink():
            assert str(device_root) not in script.read_text(errors="replace"), script


def test_setup_commands_on_the_device_install_are_one_line_naming_the_extra(device_bin, tmp_path):
    out = sh(*staged(device_bin, "pinspect-setup"), "segment", STEP, "--out", tmp_path)
    message = _one_line_error(out, "pinspect-setup")
    assert re.fullmatch(r"this command needs the 'setup' extra: pip install 'pinspect\[setup\]' \(no module named '\w+'\)",
                        message), message
    out = sh(*staged(device_bin, "pinspect-setup"), "segment", STEP, "--out", tmp_path, "--json")
    assert json.loads(out.stdout) == {"ok": False, "error": _one_line_error(out, "pinspect-setup")}


def test_modbus_commands_without_the_device_extra_are_one_line_naming_it(core_bin):
    out = sh(core_bin / "pinspect", "plc-sim", "--port", "1502", "--json")
    message = _one_line_error(out, "pinspect")
    assert message == "this command needs the 'device' extra: pip install 'pinspect[device]' (no module named 'pymodbus')"
    assert json.loads(out.stdout) == {"ok": False, "error": message}


def test_an_oak_camera_without_the_oak_extra_is_refused_in_one_line(device_bin, tmp_path):
    config = tmp_path / "oak.yaml"
    config.write_text("camera: {source: depthai}\n")
    for extra in ([], ["--validate-config"]):
        message = _one_line_error(sh(*staged(device_bin, "pinspect"), "run", "--config", config, *extra), "pinspect")
        assert message == f"{config}: camera.source depthai needs the 'oak' extra: pip install 'pinspect[oak]'"


def test_without_journald_the_daemon_logs_text_and_still_notifies_systemd(device_bin, tmp_path):
    cfg = write_config(tmp_path)
    sock_path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as notify:
        notify.bind(str(sock_path))
        notify.settimeout(30)
        # as systemd starts it: JOURNAL_STREAM and INVOCATION_ID set, which picks journald when it is there
        env = clean_env(NOTIFY_SOCKET=str(sock_path), JOURNAL_STREAM="8:1234", INVOCATION_ID="0" * 32)
        proc = subprocess.Popen([*staged(device_bin, "pinspect"), "run", "--config", cfg["source"]], cwd=tmp_path, env=env,
                                stderr=subprocess.PIPE, text=True)
        try:
            messages = [notify.recv(4096).decode()]
            while not messages[-1].startswith("READY=1"):
                messages.append(notify.recv(4096).decode())
            proc.send_signal(signal.SIGTERM)
            while not messages[-1].startswith("STOPPING=1"):
                messages.append(notify.recv(4096).decode())
            _, err = proc.communicate(timeout=30)
        finally:
            proc.kill()
    assert proc.returncode == 0, err
    assert re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} INFO pinspect", err, re.M), err


def test_the_aarch64_wheelhouse_holds_only_binary_wheels_for_that_box(wheel):
    out = CACHE / "wheelhouse-aarch64"
    shutil.rmtree(out, ignore_errors=True)
    checked("bash", REPO / "deploy/wheelhouse.sh", "-o", out, "--arch", "aarch64", "--extras", "device,oak",
            "--wheel", wheel, env=clean_env(PYTHON=sys.executable))
    names = sorted(p.name for p in out.glob("*.whl"))
    dists = {n.split("-")[0].lower() for n in names}
    assert {"pinspect", "numpy", "opencv_python_headless", "pyyaml", "pymodbus", "pyserial", "cryptography", "depthai"} <= dists
    for n in names:
        platform = n[:-4].split("-")[-1]
        assert platform == "any" or all(p.endswith("_aarch64") for p in platform.split(".")), n
        assert not n.startswith("pinspect-") or n == wheel.name
    assert len(dists) == len(names), names  # one wheel per distribution


def test_install_sh_journald_uses_debians_python3_systemd_offline(wheelhouse, tmp_path):
    """--journald: a venv of Debian's python3 with --system-site-packages sees python3-systemd; no compiler, no network."""
    debian = subprocess.run(["/usr/bin/python3", "-c", "import sys, systemd.journal; print(sys.version_info[:2])"],
                            capture_output=True, text=True)
    if debian.returncode != 0 or debian.stdout.strip() != f"{sys.version_info[:2]}":
        assert "journald" not in os.environ.get("PINSPECT_EXTRAS", ""), \
            f"make test needs Debian's python3-systemd: {debian.stderr}"
        pytest.skip(f"no Debian python3 {sys.version_info[:2]} with python3-systemd here")
    root = tmp_path / "root"
    env = clean_env()
    env["PATH"] = f"/usr/bin{os.pathsep}{env['PATH']}"  # install.sh's python3 is Debian's, as on a box
    checked(*no_network_prefix(), "bash", REPO / "deploy/install.sh", "--destdir", root, "--wheelhouse", wheelhouse,
            "--journald", env=env)
    venv = root / "opt/pinspect/venv"
    out = json.loads(checked(*staged(venv / "bin", "pinspect"), "version", "--json").stdout)
    assert out["extras"]["journald"] == {"systemd-python": "235"}
    probe = "from service.daemon.log import configure_logging; print(type(configure_logging()).__name__)"
    assert checked(venv / "bin/python", "-c", probe, env=clean_env(JOURNAL_STREAM="8:1234")).stdout.strip() == "JournalHandler"
