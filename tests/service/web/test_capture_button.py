"""The page's capture button in a real browser: behind the token, N frames into a folder under the state folder,
its progress shown on the page; a folder name with a path in it, or no token, is refused by the server."""

import asyncio

import aiohttp
from browser_support import Browser
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, wait_until, write_config

from service.modbus.plc_sim import run_plc_sim

TOKEN = "s3cret-token-for-the-cell"


def test_the_capture_button_saves_frames_under_the_state_folder(tmp_path):
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(make_bundle(tmp_path / "p.pinb"))}],
                                  "startup_recipe": 1, "web": {"actions": True, "token": TOKEN}})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            base = f"http://127.0.0.1:{d.web.address[1]}"
            async with aiohttp.ClientSession() as s:
                refused = []
                for headers, body in (({}, {"frames": 2, "folder": "cell1"}),
                                      ({"Authorization": f"Bearer {TOKEN}"}, {"frames": 2, "folder": "../cell1"}),
                                      ({"Authorization": f"Bearer {TOKEN}"}, {"frames": 2})):
                    async with s.post(f"{base}/api/action/capture", headers=headers, json=body) as r:
                        refused.append((r.status, await r.text()))
            async with Browser(tmp_path / "chromium") as b:
                await b.goto(base + "/")
                await b.wait_for("!document.querySelector('#actions').hidden")
                await b.evaluate(f"""(() => {{
                  document.querySelector('#token').value = '{TOKEN}';
                  document.querySelector('#capture-frames').value = '2';
                  document.querySelector('#capture-folder').value = 'cell1';
                  document.querySelector('button[data-action=capture]').click();
                }})()""")
                await b.wait_for("document.querySelector('#action-result').textContent === 'capture: sent'")
                armed = await b.evaluate("document.querySelector('#capture-state').textContent")
                await run_plc_sim("127.0.0.1", port_of(d), cycles=3)
                await wait_until(lambda: d.capture.doc()["state"] == "done")
                await b.wait_for("document.querySelector('#capture-state').textContent.startsWith('capture done')")
                shown = await b.evaluate("document.querySelector('#capture-state').textContent")
            return refused, armed, shown

    refused, armed, shown = asyncio.run(main())
    folder = tmp_path / "state" / "captures" / "cell1"
    assert [status for status, _ in refused] == [401, 400, 400]
    assert refused[1][1].startswith("capture: folder '../cell1': a plain name")
    assert armed == f"capture capturing: 0 of 2 frames in {folder}"
    assert shown == f"capture done: 2 of 2 frames in {folder}"
    assert sorted(p.name for p in folder.iterdir()) == ["capture.json", "frame_0000.png", "frame_0001.png"]
