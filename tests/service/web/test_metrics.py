"""/metrics in Prometheus' text format, scraped while plc-sim runs its cycles (real daemon, real server),
parsed with prometheus_client's own parser, as a monitoring stack would read it."""

import asyncio

import aiohttp
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, write_config
from prometheus_client.parser import text_string_to_metric_families

from service.modbus.plc_sim import run_plc_sim

CYCLES = 12


def _samples(text: str) -> dict:
    """{(name, frozenset(labels)): value} of every sample."""
    return {(s.name, frozenset(s.labels.items())): s.value for f in text_string_to_metric_families(text) for s in f.samples}


def test_metrics_scraped_during_plc_sim_cycles(tmp_path):
    bundle = make_bundle(tmp_path / "p.pinb", part_id="part7", version=3)
    cfg = write_config(tmp_path, {"recipes": [{"number": 4, "bundle": str(bundle)}], "startup_recipe": 4},
                       frames=(10, 250, 20))  # 250: pin 2 bent, a pin_defect every third cycle

    async def main():
        async with running(cfg, inspector_factory=factory(delay_s=0.02)) as d:
            url = f"http://127.0.0.1:{d.web.address[1]}/metrics"
            scrapes = []
            async with aiohttp.ClientSession() as s:
                async def scrape_until(done: asyncio.Task):
                    while not done.done():
                        async with s.get(url) as r:
                            assert r.status == 200 and r.headers["Content-Type"].startswith("text/plain; version=0.0.4")
                            scrapes.append(_samples(await r.text()))
                        await asyncio.sleep(0.03)

                plc = asyncio.create_task(run_plc_sim("127.0.0.1", port_of(d), cycles=CYCLES))
                await asyncio.gather(plc, scrape_until(plc))
                await asyncio.sleep(0.3)  # a heartbeat period: HEARTBEAT moves between the scrapes
                async with s.get(url) as r:
                    scrapes.append(_samples(await r.text()))
            return plc.result(), scrapes

    out, scrapes = asyncio.run(main())
    assert out["ok"] and len(scrapes) >= 4
    cycles = [m[("pinspect_cycles_total", frozenset())] for m in scrapes]
    assert cycles == sorted(cycles) and 0 < len(set(cycles)) and cycles[-1] == CYCLES  # seen rising, during the run
    assert any(0 < c < CYCLES for c in cycles)
    last = scrapes[-1]
    codes = out["summary"]["codes"]
    assert last[("pinspect_results_total", frozenset({("code", "accept")}))] == codes["accept"] == 8
    assert last[("pinspect_results_total", frozenset({("code", "pin_defect")}))] == codes["pin_defect"] == 4
    assert last[("pinspect_results_total", frozenset({("code", "internal_error")}))] == 0  # every code from the start
    assert last[("pinspect_cycle_seconds_count", frozenset())] == CYCLES
    assert last[("pinspect_cycle_seconds_bucket", frozenset({("le", "+Inf")}))] == CYCLES
    assert 0.02 * CYCLES <= last[("pinspect_cycle_seconds_sum", frozenset())] <= sum(
        c["trigger_to_valid_ms"] for c in out["cycles"]) / 1000 + 0.01 * CYCLES
    assert last[("pinspect_camera_ok", frozenset())] == 1.0 and last[("pinspect_ready", frozenset())] == 1.0
    assert last[("pinspect_bundle_version", frozenset({("recipe", "4"), ("part", "part7")}))] == 3
    beats = [m[("pinspect_heartbeat", frozenset())] for m in scrapes]
    assert beats[-1] > beats[0]
    assert ("pinspect_info", frozenset({("version", __import__("service").__version__)})) in last
