"""`pinspect run`, `plc-sim` and `status` as a user meets them: exit codes, one-line errors, --json."""

import json
import signal
import socket
import subprocess
import sys
import time

from daemon_support import write_config

from service.cli import main


def _one_line_error(capsys, argv) -> str:
    """The error: the last line of stderr (the daemon may have logged its start and stop before it)."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    last = err.splitlines()[-1]
    assert last.startswith("pinspect: error: ")
    return last


def test_run_with_a_bad_config_is_one_line_exit_2(tmp_path, capsys):
    assert "nope.yaml: file not found" in _one_line_error(capsys, ["run", "--config", str(tmp_path / "nope.yaml")])
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: {source: replay, path: x}\nmodbus: {port: -1}\n")
    assert "bad.yaml:2: modbus.port" in _one_line_error(capsys, ["run", "--config", str(bad), "--validate-config"])


def test_run_on_a_port_in_use_is_one_line_exit_2(tmp_path, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        cfg = write_config(tmp_path, {"modbus": {"port": busy.getsockname()[1]}})
        err = _one_line_error(capsys, ["run", "--config", cfg["source"]])
    assert "modbus: cannot listen on 127.0.0.1:" in err


def test_run_with_an_unwritable_state_dir_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    cfg = write_config(tmp_path, {"state": {"dir": str(tmp_path / "file" / "state")}})
    assert "not writable" in _one_line_error(capsys, ["run", "--config", cfg["source"]])


def test_plc_sim_without_a_server_is_one_line_exit_2(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    err = _one_line_error(capsys, ["plc-sim", "--port", str(port), "--timeout", "0.5"])
    assert f"cannot connect to a Modbus server at 127.0.0.1:{port}" in err


def test_plc_sim_and_status_against_a_running_daemon(tmp_path, capsys):
    cfg = write_config(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "run", "--config", cfg["source"]], stderr=subprocess.PIPE, text=True
    )
    try:
        status_file = tmp_path / "state" / "status.json"
        deadline = time.monotonic() + 20
        while not (status_file.exists() and json.loads(status_file.read_text()).get("modbus")):
            assert time.monotonic() < deadline and proc.poll() is None, "daemon did not start"
            time.sleep(0.05)
        port = json.loads(status_file.read_text())["modbus"][1]
        assert main(["plc-sim", "--port", str(port), "--cycles", "3", "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["ok"] and out["summary"]["cycles"] == 3 and out["summary"]["codes"] == {"no_recipe": 3}
        assert set(out["cycles"][0]) >= {"result_code", "dx_mm", "dy_mm", "dtheta_deg", "match_score", "pins_ok", "trigger_to_valid_ms"}
        assert main(["plc-sim", "--port", str(port), "--cycles", "1"]) == 0
        text = capsys.readouterr().out
        assert "#1: no_recipe" in text and "trigger -> RESULT_VALID median" in text
        deadline = time.monotonic() + 5
        while json.loads((tmp_path / "state" / "last_result.json").read_text())["result_id"] != 4:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert main(["status", "--config", cfg["source"]]) == 0
        text = capsys.readouterr().out
        assert f"running (pid {proc.pid}), modbus 127.0.0.1:{port}, no recipe, camera ok" in text
        assert "last result #4" in text and "last rejected image: none" in text
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0, proc.stderr.read()
        proc.stderr.close()
    # stopped: what it last served, never "camera ok" for a camera nobody holds now
    assert main(["status", "--config", cfg["source"]]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("pinspect: not running (its last status ") and f"modbus 127.0.0.1:{port}, no recipe)" in first
    assert "camera" not in first


def test_validate_config_refuses_a_missing_bundle_or_camera_folder(tmp_path, capsys):
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": "gone.pinb"}]})
    err = _one_line_error(capsys, ["run", "--config", cfg["source"], "--validate-config"])
    assert err.endswith(f"pinspect.yaml: recipes[0].bundle: {tmp_path / 'gone.pinb'}: no such file")
    cfg = write_config(tmp_path, {"camera": {"path": "no-frames"}}, name="cam.yaml")
    err = _one_line_error(capsys, ["run", "--config", cfg["source"], "--validate-config"])
    assert err.endswith(f"cam.yaml: camera.path: {tmp_path / 'no-frames'}: no such folder")
    cfg = write_config(tmp_path, name="good.yaml")
    assert main(["run", "--config", cfg["source"], "--validate-config"]) == 0
    assert capsys.readouterr().out.strip().endswith("good.yaml: valid")


def test_teach_against_a_stopped_daemon_is_one_line(tmp_path):
    """Only our line on stderr: pymodbus' own "Failed to connect" warning is not repeated before it."""
    cfg = write_config(tmp_path)
    out = subprocess.run([sys.executable, "-m", "service.cli", "teach", "--config", cfg["source"], "--timeout", "1"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.splitlines() == [f"pinspect: error: cannot connect to a Modbus server at 127.0.0.1:{cfg['modbus']['port']}"]


def test_bundle_without_an_action_shows_its_own_help(capsys):
    assert main(["bundle"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: pinspect bundle") and "rollback" in err and "plc-sim" not in err
    assert err.strip().splitlines()[-1] == ("pinspect: error: pinspect bundle: give an action: install, list, activate, "
                                            "remove, rollback, verify")
