"""deploy/ansible run for real: ``ansible-playbook`` installs two local boxes (staging roots reached with
``connection: local``, each with its own daemon, state folder and 127.0.0.1 ports) from an offline
wheelhouse built once for the module, then rolls signed bundles out while each box's PLC keeps
triggering: a good first version, a canary whose new version rejects good parts (rolled back, the
roll-out stopped, the other box untouched), a good version everywhere, and second runs that change
nothing.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import urllib.request

import pytest
import yaml
from fleet_support import (
    REPO,
    Plc,
    ansible_playbook_command,
    clean_env,
    derived_bundle,
    make_boxes,
    playbook,
    recap,
    write_inventory,
)

from setup_tools.build.bundle_builder import load_signing_key

if ansible_playbook_command() is None:
    assert "dev" not in os.environ.get("PINSPECT_EXTRAS", ""), "make test needs ansible-playbook (the dev extra's ansible-core)"
    pytest.skip("no ansible-playbook here (pip install 'pinspect[dev]')", allow_module_level=True)

PLC_ADDRESS = "10.20.1.5"  # the cells' PLC in the inventory: it must reach the unit's IP filter


def _setup_cli(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "setup_tools.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finished(proc: subprocess.Popen, timeout: float = 600) -> str:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"{proc.args}: exit {proc.returncode}\n{out}\n{err}"
    return out


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """Two boxes installed by install.yml, their PLCs triggering; yields (boxes, inventory, run, first install's output)."""
    top = tmp_path_factory.mktemp("fleet")
    (top / "home").mkdir()
    key = top / "plant.key"
    _finished(_setup_cli("keygen", "-o", key))
    # the wheelhouse, the bundle and the parts' images at once: three processes for two cores' worth of waiting
    wheelhouses = top / "wheelhouse"
    building = [
        subprocess.Popen(["bash", REPO / "deploy/wheelhouse.sh", "-o", wheelhouses / "x86_64", "--arch", "x86_64",
                          "--extras", "device"], env={**clean_env(), "PYTHON": sys.executable}, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True),
        _setup_cli("build", "led5mm", "-o", top / "led5mm-1.pinb", "--pose", "front", "--sign-key", key),
        _setup_cli("simulate", "led5mm", "--frames", "3", "--out", top / "good_parts", "--seed", "3", "--bent-fraction", "0",
                   "--noise", "2", "--blur", "0.7"),
    ]
    for proc in building:
        _finished(proc)
    boxes = make_boxes(top, ("cell-a", "cell-b"))
    inventory = write_inventory(top / "inventory.yml", boxes, wheelhouses=wheelhouses, frames=top / "good_parts",
                                trusted_key=(top / "plant.key.pub").read_text().strip(), plc_address=PLC_ADDRESS)

    def run(name, *extra):
        return playbook(inventory, name, *extra, home=top / "home")

    first = run("install.yml")
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-2000:]
    plcs = [Plc(b.modbus_port) for b in boxes]
    for plc in plcs:
        plc.start()
    try:
        yield boxes, top, run, first
    finally:
        for plc in plcs:
            plc.stop()
        for b in boxes:  # the daemons install.yml started
            subprocess.run(["start-stop-daemon", "--stop", "--pidfile", b.state / "pinspect.pid", "--retry", "TERM/10/KILL/5"],
                           capture_output=True)


def _active(box) -> dict:
    out = box.pinspect("bundle", "list", "--json")
    assert out.returncode == 0, out.stderr
    return {p["part"]: (p["active"], [v["version"] for v in p["versions"]]) for p in json.loads(out.stdout)["parts"]}


def test_install_templates_the_config_and_ip_filter_and_a_second_run_changes_nothing(fleet):
    boxes, _, run, first = fleet
    assert {h: r["changed"] > 0 for h, r in recap(first).items()} == {b.name: True for b in boxes}
    for b in boxes:
        config = (b.root / "etc/pinspect/pinspect.yaml").read_text()
        assert f"port: {b.modbus_port}" in config and f"- {PLC_ADDRESS}" in config, config
        drop_in = (b.root / "etc/systemd/system/pinspect.service.d/50-ip-filter.conf").read_text()
        assert f"IPAddressAllow={PLC_ADDRESS}/32" in drop_in.splitlines(), drop_in
    pids = [(b.state / "pinspect.pid").read_text() for b in boxes]
    again = run("install.yml")
    assert again.returncode == 0, again.stdout[-4000:]
    assert recap(again) == {b.name: {**recap(again)[b.name], "changed": 0, "failed": 0} for b in boxes}, again.stdout[-3000:]
    assert [(b.state / "pinspect.pid").read_text() for b in boxes] == pids  # no restart


def test_a_canary_that_rejects_good_parts_is_rolled_back_and_the_rest_keep_the_old_version(fleet):
    boxes, top, run, _ = fleet
    key = load_signing_key(top / "plant.key")
    first = run("rollout.yml", "-e", f"pinspect_bundle={top / 'led5mm-1.pinb'}")
    assert first.returncode == 0, first.stdout[-5000:]
    assert [_active(b) for b in boxes] == [{"led5mm": (1, [1])}] * 2

    bad = derived_bundle(top / "led5mm-1.pinb", top / "led5mm-2.pinb", 2, key, allowed_deviation_mm=0.001)
    t0 = time.monotonic()
    canary = run("rollout.yml", "-e", f"pinspect_bundle={bad}")
    print(f"canary roll-out: {time.monotonic() - t0:.1f} s")
    assert canary.returncode != 0, canary.stdout[-5000:]
    verdict = r"led5mm v2: (\d+) of \1 cycles rejected, READY; v1 before: 0 of \d+: worse, rolled back to v1"
    assert re.search(verdict, canary.stdout), canary.stdout[-5000:]
    assert _active(boxes[0]) == {"led5mm": (1, [1, 2])}, canary.stdout[-5000:]  # the canary: v2 installed, v1 active
    assert _active(boxes[1]) == {"led5mm": (1, [1])}  # never reached
    summary = recap(canary)
    assert summary[boxes[0].name]["failed"] == 1 and summary[boxes[1].name]["changed"] == 0, canary.stdout[-3000:]

    good = derived_bundle(top / "led5mm-1.pinb", top / "led5mm-3.pinb", 3, key)
    everywhere = run("rollout.yml", "-e", f"pinspect_bundle={good}")
    assert everywhere.returncode == 0, everywhere.stdout[-5000:]
    assert [_active(b)["led5mm"][0] for b in boxes] == [3, 3]
    assert len(re.findall(r"led5mm v3: 0 of \d+ cycles rejected, READY; v1 before: 0 of \d+: kept", everywhere.stdout)) == 2, \
        everywhere.stdout[-5000:]
    again = run("rollout.yml", "-e", f"pinspect_bundle={good}")
    assert again.returncode == 0 and {h: r["changed"] for h, r in recap(again).items()} == {b.name: 0 for b in boxes}, \
        again.stdout[-3000:]


def test_prometheus_targets_from_the_inventory_and_a_dashboard_of_what_the_boxes_serve(fleet):
    boxes, top, run, _ = fleet
    targets_file = top / "pinspect-targets.yml"
    out = run("monitoring.yml", "-e", f"prometheus_targets_file={targets_file}")
    assert out.returncode == 0, out.stdout[-3000:]
    targets = yaml.safe_load(targets_file.read_text())
    assert targets == [{"targets": [f"127.0.0.1:{b.web_port}"], "labels": {"cell": b.name, "line": "pinspect"}} for b in boxes]
    scrape = yaml.safe_load((REPO / "deploy/monitoring/prometheus.yml").read_text())
    (job,) = scrape["scrape_configs"]
    assert job["metrics_path"] == "/metrics" and job["file_sd_configs"][0]["files"] == ["/etc/prometheus/pinspect-targets.yml"]
    assert "prometheus_targets_file: /etc/prometheus/pinspect-targets.yml" in (REPO / "deploy/ansible/monitoring.yml").read_text()

    served = set()
    for line in urllib.request.urlopen(f"http://127.0.0.1:{boxes[0].web_port}/metrics", timeout=10).read().decode().splitlines():
        if not line.startswith("#"):
            served.add(re.match(r"[a-zA-Z_:][a-zA-Z0-9_:]*", line)[0])
    dashboard = json.loads((REPO / "deploy/monitoring/grafana-dashboard.json").read_text())
    (cell,) = [v for v in dashboard["templating"]["list"] if v["name"] == "cell"]
    assert cell["definition"] == "label_values(pinspect_info, cell)" and cell["multi"] and cell["includeAll"]
    panels = dashboard["panels"]
    assert len({p["id"] for p in panels}) == len(panels)
    exprs = {p["title"]: [t["expr"] for t in p["targets"]] for p in panels}
    for title, queries in exprs.items():
        for q in queries:
            assert 'cell=~"$cell"' in q, (title, q)
            named = set(re.findall(r"\bpinspect_[a-z_]+", q))
            assert named and named <= served, (title, named - served)
    used = {n for queries in exprs.values() for q in queries for n in re.findall(r"\bpinspect_[a-z_]+", q)}
    assert {"pinspect_cycles_total", "pinspect_results_total", "pinspect_cycle_seconds_bucket", "pinspect_camera_ok",
            "pinspect_bundle_version", "pinspect_ready"} <= used
