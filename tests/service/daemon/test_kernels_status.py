"""Which kernel form serves, said where an operator looks: the start's log line, systemd's STATUS=,
status.json and ``pinspect status``, the page's device document and /metrics (real daemon and server)."""

import asyncio
import json
import logging

import aiohttp
import pytest
from bundle_support import make_bundle
from daemon_support import factory, running, write_config
from prometheus_client.parser import text_string_to_metric_families

from service.cli import main as cli
from service.daemon.status import kernels_line
from service.vision import kernels


def test_the_kernel_form_is_said_in_the_log_the_status_the_page_and_the_metrics(tmp_path, caplog, capsys):
    pytest.importorskip("numba")
    assert kernels.wait_for_compiled(120), kernels.status()
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(make_bundle(tmp_path / "p.pinb"))}],
                                  "startup_recipe": 1})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            base = f"http://127.0.0.1:{d.web.address[1]}"
            async with aiohttp.ClientSession() as s:
                async with s.get(f"{base}/api/device") as r:
                    device = await r.json()
                async with s.get(f"{base}/metrics") as r:
                    metrics = {(m.name, frozenset(m.labels.items())): m.value
                               for f in text_string_to_metric_families(await r.text()) for m in f.samples}
            capsys.readouterr()
            as_json = await asyncio.to_thread(cli, ["status", "--state-dir", str(tmp_path / "state"), "--json"])
            status_json = capsys.readouterr().out
            as_text = await asyncio.to_thread(cli, ["status", "--state-dir", str(tmp_path / "state")])  # while it runs
            return device, metrics, (as_json, status_json), (as_text, capsys.readouterr().out)

    with caplog.at_level(logging.INFO, logger="pinspect"):
        device, metrics, status_json, status_text = asyncio.run(main())
    started = [r.getMessage() for r in caplog.records if r.getMessage().startswith("started: ")]
    assert len(started) == 1 and ", kernels compiled, " in started[0]
    assert device["kernels"] == {"form": "compiled", "state": "ready", "error": None}
    assert ", kernels compiled, " in device["status_line"]  # the page's header shows the status line
    assert metrics[("pinspect_kernels_compiled", frozenset())] == 1.0
    assert metrics[("pinspect_kernels_state", frozenset({("pinspect_kernels_state", "ready")}))] == 1.0
    assert metrics[("pinspect_kernels_state", frozenset({("pinspect_kernels_state", "compiling")}))] == 0.0
    assert status_json[0] == 0 and json.loads(status_json[1])["daemon"]["kernels"]["form"] == "compiled"
    assert status_text[0] == 0 and "camera ok, kernels compiled" in status_text[1]


@pytest.mark.parametrize("status, line", [
    ({"form": "compiled", "state": "ready", "error": None}, "kernels compiled"),
    ({"form": "numpy", "state": "compiling", "error": None}, "kernels numpy (compiling)"),
    ({"form": "numpy", "state": "unavailable", "error": "numba is not installed"}, "kernels numpy (unavailable)"),
    ({"form": "numpy", "state": "failed", "error": "LoweringError: x"}, "kernels numpy (failed: LoweringError: x)"),
])
def test_the_kernel_line_names_the_form_and_why_not_compiled(status, line):
    assert kernels_line(status) == line
