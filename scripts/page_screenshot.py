#!/usr/bin/env python3
"""The README's picture of the commissioning page (docs/page.png): a daemon on the given frames, plc-sim
cycles, headless chromium (tests/browser_support.py), scaled to 900 px and quantised to 256 colours.

    python scripts/page_screenshot.py BUNDLE FRAMES_FOLDER [-o docs/page.png] [--cycles 3]

The frames are served in name order (camera.source: folder); the last one is what the page shows.
Needs the `device` extra, chromium and Pillow (from the `setup` extra's matplotlib).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from browser_support import Browser  # noqa: E402
from daemon_support import port_of, running, write_config  # noqa: E402

from service.modbus.plc_sim import run_plc_sim  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle")
    ap.add_argument("frames")
    ap.add_argument("-o", "--out", default=str(REPO / "docs" / "page.png"))
    ap.add_argument("--cycles", type=int, default=3)
    args = ap.parse_args()
    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = write_config(tmp, {"recipes": [{"number": 1, "bundle": str(Path(args.bundle).resolve())}], "startup_recipe": 1,
                                 "camera": {"source": "folder", "path": str(Path(args.frames).resolve())},
                                 "timeouts": {"grab_s": 2, "inspect_s": 10, "recipe_load_s": 60}}, frames=None)

        async def shoot():
            async with running(cfg) as d:
                await run_plc_sim("127.0.0.1", port_of(d), cycles=args.cycles, timeout_s=20)
                async with Browser(tmp / "chromium", width=1200, height=1250) as b:
                    await b.goto(f"http://127.0.0.1:{d.web.address[1]}/")
                    await b.wait_for(f"document.body.dataset.overlaySerial === '{args.cycles}' && "
                                     "document.querySelector('#live').naturalWidth > 0")
                    await asyncio.sleep(1.5)  # the registers and recipes panels fill in
                    return await b.screenshot(tmp / "full.png")

        full = asyncio.run(shoot())
        im = Image.open(full).convert("RGB")
        im = im.resize((900, round(im.size[1] * 900 / im.size[0])), Image.LANCZOS)
        im.quantize(colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(args.out, optimize=True)
    print(f"{args.out}: {Path(args.out).stat().st_size // 1024} kB")


if __name__ == "__main__":
    main()
