"""Logging: one structured line per cycle (journald fields), journald under systemd, repeats damped."""

import asyncio
import logging

import pytest
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, write_config

from service.daemon import log as daemon_log
from service.modbus.plc_sim import run_plc_sim


def test_one_structured_line_per_cycle(tmp_path, caplog):
    bundle = make_bundle(tmp_path / "p.pinb")
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1}, frames=(10, 250))

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            await run_plc_sim("127.0.0.1", port_of(d), cycles=3)

    with caplog.at_level(logging.INFO, logger="pinspect.cycle"):
        asyncio.run(main())
    lines = [r for r in caplog.records if r.name == "pinspect.cycle"]
    assert len(lines) == 3
    second = lines[1]
    assert second.PINSPECT_RESULT_ID == 2 and second.PINSPECT_CODE == "pin_defect" and second.PINSPECT_FAILED_PINS == "2"
    assert second.PINSPECT_ACCEPT == 0 and second.PINSPECT_DX_MM == "2.5000" and second.PINSPECT_TAG == 2
    text = second.getMessage()
    assert text.startswith("cycle result_id=2 tag=2 recipe=1 code=pin_defect accept=0 dx_mm=2.5000") and "\n" not in text


def test_journald_is_chosen_under_systemd(monkeypatch):
    journal = pytest.importorskip("systemd.journal")
    monkeypatch.setenv("JOURNAL_STREAM", "8:1234")
    handler = daemon_log.configure_logging()
    try:
        assert isinstance(handler, journal.JournalHandler)
    finally:
        logging.getLogger().removeHandler(handler)
    monkeypatch.delenv("JOURNAL_STREAM")
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    handler = daemon_log.configure_logging()
    try:
        assert type(handler) is logging.StreamHandler
    finally:
        logging.getLogger().removeHandler(handler)


def test_repeated_pymodbus_messages_are_logged_once_a_minute_per_call_site_without_dumps():
    f = daemon_log._RepeatFilter(period_s=60)

    def record(line, text):
        return logging.LogRecord("pymodbus.logging", logging.WARNING, "framer.py", line, text, (), None)

    first = record(1, "Processing: 0xde 0xad\nlast frames: 0xbe 0xef")
    assert f.filter(first) and first.getMessage() == "Processing: 0xde 0xad"  # one line, no frame dump
    assert not f.filter(record(1, "Processing: 0x01 0x02"))  # other data, same place: held back
    assert f.filter(record(2, "Failed to connect [Errno 111]"))
    f._last[("framer.py", 1)] -= 61
    later = record(1, "Processing: 0x03")
    assert f.filter(later) and later.getMessage() == "Processing: 0x03 (1 more like it held back)"
