"""The commissioning page in a real browser (Debian's headless chromium over the DevTools protocol).

The daemon runs with the real inspector on the replayed LED set; plc-sim drives cycles over Modbus;
the page, opened like a technician would, must show the last result's overlay and its table, the
history, the counts, the live picture with its focus figure, the registers, the recipes and the kept
rejects, and follow a new cycle without a reload.  A screenshot is kept under .cache/page/.
"""

import asyncio
import json
from pathlib import Path

import cv2
import numpy as np
from browser_support import Browser
from daemon_support import port_of, running, write_config

from service.modbus.plc_sim import run_plc_sim
from service.vision import overlay

SCREENSHOT = Path(__file__).parents[3] / ".cache" / "page" / "page.png"


def test_the_page_shows_what_the_device_saw(led, tmp_path):
    cfg = write_config(tmp_path, {
        "recipes": [{"number": 1, "bundle": str(led / "led5mm.pinb")}], "startup_recipe": 1,
        "camera": {"source": "replay", "path": str(led / "set")},
        "timeouts": {"grab_s": 2, "inspect_s": 10, "recipe_load_s": 60},
    }, frames=None)
    frames = sorted((led / "set").glob("frame_*.json"))
    bent = [json.loads(f.read_text())["any_bent"] for f in frames]
    # cycles while the page is open, up to a frame with a bent lead: the last result shown is a reject
    more = next(k for k in range(1, 2 * len(frames)) if bent[(2 + k - 1) % len(frames)])
    truth = [bent[i % len(frames)] for i in range(2 + more)]

    async def main():
        async with running(cfg) as d:
            first = await run_plc_sim("127.0.0.1", port_of(d), cycles=2, timeout_s=20)
            async with Browser(tmp_path / "chromium") as b:
                await b.goto(f"http://127.0.0.1:{d.web.address[1]}/")
                await b.wait_for("document.body.dataset.overlaySerial === '2'")
                before = await _read_page(b)
                # cycles while the page is open: it follows without a reload
                second = await run_plc_sim("127.0.0.1", port_of(d), cycles=more, timeout_s=20)
                await b.wait_for(f"document.body.dataset.overlaySerial === '{2 + more}'")
                await b.wait_for("document.querySelector('#live').naturalWidth > 0 && "
                                 "document.querySelector('#registers tbody').rows.length > 0 && "
                                 "document.querySelector('#recipes tbody').rows.length > 0")
                rejects = sum(not c["accept"] for c in first["cycles"] + second["cycles"])
                await b.wait_for(f"[...document.querySelectorAll('#gallery img')].filter((i) => i.naturalWidth > 0).length === {rejects}")
                after = await _read_page(b)
                await b.screenshot(SCREENSHOT)
            return first["cycles"] + second["cycles"], before, after, d.board.overlay_jpeg

    cycles, before, after, jpeg = asyncio.run(main())
    assert [c["accept"] for c in cycles] == [not b for b in truth] and not cycles[-1]["accept"]
    # the last result's table is the PLC's last result
    for page, last in ((before, cycles[1]), (after, cycles[-1])):
        assert page["code"] == f"{last['code_name']} ({last['result_code']})"
        assert page["result"].startswith(f"#{last['result_id']} ")
        assert page["dx"].startswith(f"{last['dx_mm']:.3f} mm")
        assert page["checked"] == ", ".join(map(str, last["pins_checked"])) != ""  # PIN_CHECKED
        assert page["history_ids"] == [str(c["result_id"]) for c in reversed(cycles[: len(page["history_ids"])])]
    assert len(before["history_ids"]) == 2 and len(after["history_ids"]) == len(cycles)
    # the overlay shown is the daemon's picture of the last result, its band coloured by the verdict
    shown = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert (after["overlay_w"], after["overlay_h"]) == (shown.shape[1], shown.shape[0]) == (overlay.WIDTH_PX, shown.shape[0])
    band = np.array(after["band_rgb"], dtype=int)
    accept_rgb, reject_rgb = np.array((40, 90, 40)), np.array((120, 40, 40))  # the band's BGR as RGB
    assert np.abs(band - reject_rgb).max() < 25 < np.abs(band - accept_rgb).max()
    assert np.abs(np.array(before["band_rgb"], dtype=int) - (accept_rgb if cycles[1]["accept"] else reject_rgb)).max() < 25
    counts = {k: sum(c["code_name"] == k for c in cycles) for k in {c["code_name"] for c in cycles}}
    assert all(f"{k} {n}" in after["counts"] for k, n in counts.items())
    # read-only by default: no action buttons; the live picture carries its focus figure
    assert after["actions_hidden"] is True
    assert after["live"].startswith("focus ") and float(after["live"].split()[1]) > 0
    assert any(r.startswith("100STATUS") for r in after["registers"])
    assert SCREENSHOT.stat().st_size > 10_000


async def _read_page(b) -> dict:
    return await b.evaluate("""(() => {
      const t = (id) => document.querySelector(id).textContent;
      const img = document.querySelector('#overlay');
      const c = document.createElement('canvas');
      c.width = img.naturalWidth; c.height = img.naturalHeight;
      const g = c.getContext('2d'); g.drawImage(img, 0, 0);
      const px = g.getImageData(c.width - 5, 5, 1, 1).data;
      return {
        result: t('#last-result'), code: t('#last-code'), dx: t('#last-dx'), checked: t('#last-checked'),
        history_ids: [...document.querySelectorAll('#history tbody tr')].map((r) => r.cells[0].textContent),
        counts: t('#counts'), overlay_w: img.naturalWidth, overlay_h: img.naturalHeight,
        band_rgb: [px[0], px[1], px[2]], actions_hidden: document.querySelector('#actions').hidden,
        live: t('#live-figures'),
        registers: [...document.querySelectorAll('#registers tbody tr')].map((r) => r.cells[0].textContent + r.cells[1].textContent),
      };
    })()""")


def test_a_missing_chromium_fails_saying_how_to_install_it(monkeypatch):
    """Not a skip: a CI without the browser must go red, with the line that fixes it."""
    import shutil

    import browser_support
    import pytest

    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(AssertionError, match=r"chromium is not installed: apt-get install -y chromium"):
        browser_support.chromium()
