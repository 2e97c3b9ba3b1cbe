"""``pinspect inspect``: image files inspected offline with a bundle (the device's own pipeline, no daemon)."""

from __future__ import annotations

from service.core.cli_support import Report, add_json_flag
from service.core.errors import UserError


def _inspect(args) -> Report:
    """A bundle of several views takes each part's views together: ``NAME.png`` and ``NAME.viewK.png``
    (as simulate writes)."""
    from pathlib import Path

    from service.bundle.archive import read_bundle
    from service.bundle.contract import view_count
    from service.cameras.images import read_frame_file, view_groups
    from service.core.atomic_file import atomic_write
    from service.vision.multi_view import MultiViewInspector
    from service.vision.overlay import draw_overlay, encode
    from service.vision.pipeline import Inspector

    bundle = read_bundle(args.bundle)
    views = view_count(bundle.manifest)
    inspector = Inspector(bundle) if views == 1 else MultiViewInspector(bundle)
    path = Path(args.images)
    if not path.exists():
        raise UserError(f"{path}: no such image file or folder")
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".png", ".tif", ".tiff", ".bmp", ".jpg")) if path.is_dir() else [path]
    if not files:
        raise UserError(f"{path}: no images (.png .tif .bmp .jpg)")
    overlays = Path(args.overlay) if args.overlay else None
    if overlays is not None:
        try:
            overlays.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--overlay {overlays}: cannot create the folder ({e.strerror or e})") from None
    parts = [[f] for f in files] if views == 1 else view_groups(files, views)
    rows, lines = [], []
    for group in parts:
        images = [read_frame_file(f) for f in group]
        r = inspector.inspect(images[0] if views == 1 else images)
        rows.append({"image": str(group[0]), **r.to_dict(), **({} if views == 1 else {"view_images": [str(f) for f in group]})})
        if overlays is not None:  # several views: the last view's frame with the combined result's band
            picture = overlays / f"{group[0].stem}.overlay.png"
            atomic_write(picture, encode(draw_overlay(images[-1], r, inspector)), durable=False)
            rows[-1]["overlay"] = str(picture)
        verdict = "ACCEPT" if r.accept else f"REJECT {r.code.name.lower()}"
        tilt = f"  tilt {r.tilt_deg:.2f} deg" if views > 1 else ""
        lines.append(f"{group[0].name}: {verdict}  dx {r.correction_dx_mm:+.3f} mm  dy {r.correction_dy_mm:+.3f} mm  "
                     f"dtheta {r.correction_dtheta_deg:+.3f} deg{tilt}  "
                     f"score {r.match_score:.2f}  {r.timings_ms.get('total', 0):.0f} ms" + (f"  ({r.message})" if r.message else ""))
    accepted = sum(r["accept"] for r in rows)
    lines.append(f"{accepted}/{len(rows)} accepted")
    return Report({"results": rows, "accepted": accepted, "images": len(rows)}, "\n".join(lines))


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    p = sub.add_parser("inspect", help="inspect image files offline with a bundle (the device pipeline, no daemon)")
    p.add_argument("bundle", help="part bundle (.pinb)")
    p.add_argument("images", help="an image file or a folder of them")
    p.add_argument("--overlay", metavar="DIR", help="write what the device saw on each image to DIR/NAME.overlay.png")
    add_json_flag(p)
    p.set_defaults(func=_inspect)
