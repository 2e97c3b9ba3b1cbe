"""``pinspect``: the device command line."""

from __future__ import annotations

import argparse
import asyncio
import importlib.metadata
import importlib.util
import logging
import platform

import cv2
import numpy as np

from service import __version__
from service.core.cli_support import Report, add_json_flag, add_version_flag, extra_needed, run
from service.daemon.config import DEFAULT_PATH, load_config
from service.core.errors import UserError

# The device extras of pyproject.toml: extra -> {distribution: top-level module}. `pinspect version`
# reports them; a command that imports a missing one is refused naming its extra.
EXTRAS = {
    "device": {"pymodbus": "pymodbus", "pyserial": "serial", "cryptography": "cryptography", "aiohttp": "aiohttp",
               "prometheus_client": "prometheus_client", "numba": "numba"},
    "oak": {"depthai": "depthai"},
    "journald": {"systemd-python": "systemd"},
}


def _installed(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _version(args) -> Report:
    extras = {extra: {d: _installed(d) for d in modules} for extra, modules in EXTRAS.items()}
    data = {
        "version": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "extras": extras,
    }
    lines = [f"pinspect {__version__} (python {data['python']}, numpy {data['numpy']}, opencv {data['opencv']})"]
    lines += [f"  {extra}: " + ", ".join(f"{d} {v or 'not installed'}" for d, v in packages.items())
              for extra, packages in extras.items()]
    return Report(data, "\n".join(lines))


def _run(args) -> Report:
    from service.daemon import app
    from service.daemon.log import configure_logging

    cfg = load_config(args.config)
    if cfg["camera"]["source"] == "depthai" and importlib.util.find_spec("depthai") is None:
        # refuse at start: the camera runner would retry a camera that can never open
        raise extra_needed("oak", f"{args.config}: camera.source depthai")
    if args.validate_config:
        return Report({"config": str(args.config), "valid": True}, f"{args.config}: valid")
    handler = configure_logging()
    try:
        asyncio.run(app.serve(cfg))
    finally:
        logging.getLogger().removeHandler(handler)
    return Report({"config": str(args.config), "stopped": True})


def _view_order(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        order = [int(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"--view-order {text!r}: expected view numbers separated by commas, e.g. 0,1") from None
    if not order or min(order) < 0 or max(order) > 0xFFFF:
        raise UserError(f"--view-order {text!r}: view numbers must be 0..65535")
    return order


def _plc_sim(args) -> Report:
    from service.modbus.plc_sim import run_plc_sim

    logging.getLogger("pymodbus").setLevel(logging.ERROR)  # its connect warnings repeat our one-line errors
    if args.poll_ms < 0:
        raise UserError(f"--poll-ms {args.poll_ms}: must be >= 0")
    out = asyncio.run(
        run_plc_sim(
            args.host,
            args.port,
            cycles=args.cycles,
            recipe=args.recipe,
            unit_id=args.unit_id,
            word_order=args.word_order,
            timeout_s=args.timeout,
            poll_s=args.poll_ms / 1000,
            view_order=_view_order(args.view_order),
        )
    )
    lines = []
    if out["recipe_load"]:
        r = out["recipe_load"]
        lines.append(f"recipe {r['recipe']}: {'loaded' if r['loaded'] else 'FAILED (' + r['error_name'] + ')'}")
    for c in out["cycles"]:
        views = "".join(f"  view {v['view']} {'VIEW_DONE' if v['view_done'] else 'result'} {v['trigger_to_step_ms']:.1f} ms"
                        for v in c.get("views", ()))
        tilt = f"  tilt {c['tilt_deg']:.2f}°" if "tilt_deg" in c else ""
        lines.append(
            f"#{c['tag']}: {c['code_name']:<17} dx {c['dx_mm']:+.3f} mm  dy {c['dy_mm']:+.3f} mm  "
            f"dθ {c['dtheta_deg']:+.3f}°{tilt}  score {c['match_score']:.3f}  failed pins {c['failed_pin_count']}  "
            f"{c['trigger_to_valid_ms']:.1f} ms{views}"
        )
    t = out["summary"]["trigger_to_valid_ms"]
    if t:
        lines.append(f"{len(out['cycles'])} cycles, trigger -> RESULT_VALID median {t['median']:.2f} ms, p99 {t['p99']:.2f} ms")
    if not out["ok"]:
        lines.append(f"error: {out['error']}")
    return Report(out, "\n".join(lines), ok=out["ok"])


def _status(args) -> Report:
    from service.daemon.state import StateDir

    if args.state_dir:
        state_dir = args.state_dir
    else:
        state_dir = load_config(args.config)["state"]["dir"]
    s = StateDir(state_dir).summary()
    d = s["daemon"]
    if d is None:
        lines = [f"{state_dir}: the daemon has not run here"]
    else:
        running = f"running (pid {d['pid']})" if d.get("running") else "not running"
        recipe = f"recipe {d['active_recipe']} ({d['part']['id']} v{d['part']['version']})" if d.get("part") else "no recipe"
        camera = "camera ok" if d.get("camera_ok") else f"camera fault: {d.get('camera_fault')}"
        lines = [f"pinspect: {running}, modbus {d.get('modbus')}, {recipe}, {camera}"]
    r = s["last_result"]
    if r:
        lines.append(
            f"last result #{r['result_id']} ({r['at']}): {r['code_name']}, dx {r['correction_dx_mm']:+.3f} mm, "
            f"dy {r['correction_dy_mm']:+.3f} mm, dθ {r['correction_dtheta_deg']:+.3f}°, failed pins {r['failed_pins']}"
        )
    for number, t in s["teach_references"].items():
        lines.append(f"recipe {number}: reference taught {t['taught_at']} ({t['part_id']} v{t['part_version']})")
    lines.append(f"last rejected image: {s['last_rejected_image'] or 'none'}")
    return Report(s, "\n".join(lines))


def _inspect(args) -> Report:
    """Offline inspection of image files with a bundle: the device's own pipeline, no daemon.  A bundle of
    several views takes each part's views together: ``NAME.png`` and ``NAME.viewK.png`` (as simulate writes)."""
    from pathlib import Path

    from service.core.atomic_file import atomic_write
    from service.bundle.archive import read_bundle
    from service.vision.overlay import draw_overlay, encode
    from service.bundle.contract import view_count
    from service.vision.multi_view import MultiViewInspector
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
    parts = [[f] for f in files] if views == 1 else _view_groups(files, views)
    rows, lines = [], []
    for group in parts:
        images = []
        for f in group:
            images.append(_frame(f))
        r = inspector.inspect(images[0] if views == 1 else images)
        rows.append({"image": str(group[0]), **r.to_dict(), **({} if views == 1 else {"view_images": [str(f) for f in group]})})
        if overlays is not None:  # several views: the last view's frame with the combined result's band
            picture = overlays / f"{group[0].stem}.overlay.png"
            atomic_write(picture, encode(draw_overlay(images[-1], r, inspector)), durable=False)
            rows[-1]["overlay"] = str(picture)
        verdict = "ACCEPT" if r.accept else f"REJECT {r.code.name.lower()}"
        tilt = f"  tilt {r.tilt_deg:.2f} deg" if views > 1 else ""
        lines.append(f"{group[0].name}: {verdict}  dx {r.correction_dx_mm:+.3f} mm  dy {r.correction_dy_mm:+.3f} mm  dtheta {r.correction_dtheta_deg:+.3f} deg{tilt}  "
                     f"score {r.match_score:.2f}  {r.timings_ms.get('total', 0):.0f} ms" + (f"  ({r.message})" if r.message else ""))
    accepted = sum(r["accept"] for r in rows)
    lines.append(f"{accepted}/{len(rows)} accepted")
    return Report({"results": rows, "accepted": accepted, "images": len(rows)}, "\n".join(lines))


def _registers(args) -> Report:
    from service.modbus import register_table as table

    rows = table.rows()
    text = table.csv_text() if args.csv else table.markdown() if args.markdown else table.text()
    return Report({"registers": rows}, text)


def _teach(args) -> Report:
    """TEACH_REFERENCE from the command line: on the running daemon over its Modbus port (the part in the
    gripper now), or offline on a frame file into the state folder (taken at the daemon's next recipe load)."""
    cfg = load_config(args.config)
    number = args.recipe or cfg["startup_recipe"] or (cfg["recipes"][0]["number"] if len(cfg["recipes"]) == 1 else 0)
    if args.frame:
        return _teach_offline(cfg, number, args.frame)
    from service.modbus.plc_sim import teach_reference

    m = cfg["modbus"]
    host = "127.0.0.1" if m["host"] in ("0.0.0.0", "::") else m["host"]
    out = asyncio.run(teach_reference(host, m["port"], recipe=args.recipe, unit_id=m["unit_id"], word_order=m["word_order"],
                                      timeout_s=args.timeout))
    out.update(mode="daemon", host=host, port=m["port"])
    text = (f"recipe {out['active_recipe']}: reference taught by the running daemon (pinspect status shows it)" if out["ok"]
            else f"teach failed: ERROR_CODE {out['error_code']} {out['error_name']} (the old reference stays)")
    return Report(out, text, ok=out["ok"])


def _teach_offline(cfg: dict, number: int, frame_file: str) -> Report:
    from service.bundle.store import store_for
    from service.daemon.app import teach_refusal, with_min_score
    from service.daemon.state import StateDir
    from service.vision.pipeline import Inspector

    recipe = next((r for r in cfg["recipes"] if r["number"] == number), None)
    if recipe is None:
        raise UserError(f"--recipe {number or '(none)'}: not in {cfg['source']} (recipes: "
                        f"{', '.join(str(r['number']) for r in cfg['recipes']) or 'none'})")
    store = store_for(cfg)
    bundle = store.read(recipe["bundle"] or store.active_path(recipe["part"]))
    image = _frame(frame_file)
    result = Inspector(with_min_score(bundle, recipe["min_score"])).inspect(image)
    refused = teach_refusal(bundle, result, cfg["teach"])
    data = {"mode": "offline", "recipe": number, "frame": frame_file, "result": result.to_dict()}
    if refused is not None:
        data.update(ok=False, error_code=int(refused[0]), error_name=refused[0].name.lower(), reason=refused[1])
        return Report(data, f"teach refused ({refused[1]}); the old reference stays", ok=False)
    state = StateDir(cfg["state"]["dir"])
    state.prepare()
    path = state.save_teach_reference(number, result.g_T_obj, part_id=bundle.part_id, part_version=bundle.version)
    data.update(ok=True, path=str(path))
    return Report(data, f"recipe {number}: reference taught from {frame_file} into {path} "
                        "(a running daemon takes it at its next recipe load or restart)")


def _view_groups(files: list, views: int) -> list[list]:
    """Files grouped per part: ``NAME.ext`` then ``NAME.view1.ext`` ...; a part missing a view is a user error."""
    import re

    named = {}
    for f in files:
        m = re.match(r"^(.*?)(?:\.view(\d+))?$", f.stem)
        named.setdefault(m.group(1), {})[int(m.group(2) or 0)] = f
    groups = []
    for stem, by_view in sorted(named.items()):
        if sorted(by_view) != list(range(views)):
            raise UserError(f"{stem}: views {sorted(by_view)} found, the bundle has {views} (NAME.png, NAME.view1.png, ...)")
        groups.append([by_view[k] for k in range(views)])
    return groups


def _store(args):
    """The bundle store of ``--config`` (its trusted keys and keep count), at ``--state-dir`` if given."""
    from pathlib import Path

    from service.bundle.store import BundleStore, store_for

    store = store_for(load_config(args.config))
    if args.state_dir:
        store = BundleStore(Path(args.state_dir) / "bundles", trusted_keys=store.trusted_keys, keep_versions=store.keep_versions)
    return store


def _bundle_install(args) -> Report:
    if args.host:
        from service.bundle.store import remote_install

        commands = remote_install(args.host, args.file, activate=args.activate)
        return Report({"host": args.host, "file": args.file, "commands": commands}, f"{args.file}: installed on {args.host}")
    out = _store(args).install(args.file, activate=args.activate)
    done = "installed" if out["installed"] else "already installed"
    pruned = f"; removed old v{', v'.join(map(str, out['pruned']))}" if out["pruned"] else ""
    return Report(out, f"{out['part']} v{out['version']}: {done}, active v{out['active']}{pruned}")


def _bundle_list(args) -> Report:
    parts = _store(args).listing()
    lines = [f"{p['part']}: " + ", ".join(f"v{v['version']} (tool {v['tool_version']}{', active' if v['version'] == p['active'] else ''})"
                                          for v in p["versions"]) for p in parts]
    return Report({"parts": parts}, "\n".join(lines) or "no bundles installed")


def _bundle_activate(args) -> Report:
    out = _store(args).activate(args.part, args.version)
    return Report(out, f"{args.part}: v{out['active']} active (was {'v' + str(out['previous']) if out['previous'] else 'none'})")


def _bundle_rollback(args) -> Report:
    out = _store(args).rollback(args.part)
    return Report(out, f"{args.part}: rolled back to v{out['active']} (was v{out['previous']})")


def _bundle_remove(args) -> Report:
    out = _store(args).remove(args.part, args.version)
    return Report(out, f"{args.part}: v{args.version} removed")


def _bundle_verify(args) -> Report:
    """Verify a bundle file as the device's store would (its keys, a signature required unless allow_unsigned);
    without a config only when the default config is absent (a workstation: no signature rule)."""
    from pathlib import Path

    from service.bundle.archive import read_bundle

    device = Path(args.config).exists() or args.config != str(DEFAULT_PATH)
    b = _store(args).read(args.file) if device else read_bundle(args.file)
    unsigned = "unsigned, accepted (bundles.allow_unsigned)" if device else "signature not checked (no device config)"
    signature = f"signed by {b.signed_by[:16]}..." if b.signed_by else unsigned
    data = {"file": args.file, "valid": True, "part": b.part_id, "version": b.version, "signed_by": b.signed_by,
            "arrays": sorted(b.arrays)}
    return Report(data, f"{args.file}: valid, {b.part_id} v{b.version}, {signature}")


def _add_bundle_commands(sub) -> None:
    bundle = sub.add_parser("bundle", help="the device's bundle store: install, list, activate, rollback, remove, verify")
    commands = bundle.add_subparsers(metavar="ACTION")

    def action(name, func, help):
        p = commands.add_parser(name, help=help)
        p.add_argument("--config", default=str(DEFAULT_PATH), help=f"device config YAML (default {DEFAULT_PATH})")
        p.add_argument("--state-dir", help="use this state folder's store instead of the config's")
        add_json_flag(p)
        p.set_defaults(func=func)
        return p

    p = action("install", _bundle_install, "verify a bundle and add it to the store (the first of a part becomes active)")
    p.add_argument("file", help="part bundle (.pinb)")
    p.add_argument("--activate", action="store_true", help="make it the part's active version")
    p.add_argument("--host", help="install on this device instead, through the system's scp and ssh")
    action("list", _bundle_list, "installed parts and versions, the active one marked")
    for name, func, help in (("activate", _bundle_activate, "make an installed version active (the daemon takes it before its next trigger)"),
                             ("remove", _bundle_remove, "delete an installed version (never the active one)")):
        p = action(name, func, help)
        p.add_argument("part")
        p.add_argument("version", type=int)
    p = action("rollback", _bundle_rollback, "activate the newest installed version older than the active one")
    p.add_argument("part")
    p = action("verify", _bundle_verify, "check a bundle file: names, sizes, checksums, schema, signature")
    p.add_argument("file", help="part bundle (.pinb)")


def _frame(path) -> np.ndarray:
    """An image file as the camera would deliver it (colour converted to grey); a one-line error otherwise."""
    from service.cameras.base import CameraError
    from service.cameras.images import read_frame

    try:
        return read_frame(path)
    except CameraError as e:
        raise UserError(str(e)) from None


def _port(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1..65535, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pinspect", description="pinspect device: in-hand pose and pin inspection")
    add_version_flag(parser)
    sub = parser.add_subparsers(metavar="COMMAND")
    p = sub.add_parser("version", help="software and package versions on this device")
    add_json_flag(p)
    p.set_defaults(func=_version)

    p = sub.add_parser("run", help="the device daemon: camera, bundles, Modbus, systemd notify")
    p.add_argument("--config", default=str(DEFAULT_PATH), help=f"device config YAML (default {DEFAULT_PATH})")
    p.add_argument("--validate-config", action="store_true", help="check the config and exit")
    add_json_flag(p)
    p.set_defaults(func=_run)

    p = sub.add_parser("plc-sim", help="play the PLC: recipe load and N trigger handshakes over Modbus TCP")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=_port, default=502)
    p.add_argument("--cycles", type=int, default=1, help="trigger handshakes to run (default 1)")
    p.add_argument("--recipe", type=int, help="load this recipe number first")
    p.add_argument("--unit-id", type=int, default=1, help="Modbus unit id (default 1)")
    p.add_argument("--word-order", choices=("big", "little"), default="big", help="32-bit word order of the device")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each handshake step")
    p.add_argument("--poll-ms", type=float, default=2.0, help="ms between STATUS polls, like a PLC task's scan (default 2)")
    p.add_argument("--view-order", help="VIEW values sent per part, e.g. '0,1' (default: 0 .. VIEWS_EXPECTED - 1; "
                                        "another order commissions the PLC's VIEW_MISSING path)")
    add_json_flag(p)
    p.set_defaults(func=_plc_sim)

    p = sub.add_parser("inspect", help="inspect image files offline with a bundle (the device pipeline, no daemon)")
    p.add_argument("bundle", help="part bundle (.pinb)")
    p.add_argument("images", help="an image file or a folder of them")
    p.add_argument("--overlay", metavar="DIR", help="write what the device saw on each image to DIR/NAME.overlay.png")
    add_json_flag(p)
    p.set_defaults(func=_inspect)

    p = sub.add_parser("registers", help="the Modbus register map (from service/modbus/registers.py)")
    form = p.add_mutually_exclusive_group()
    form.add_argument("--csv", action="store_true", help="as CSV (address, count, name, access, type, scale, unit, content)")
    form.add_argument("--markdown", action="store_true", help="as the README's table")
    add_json_flag(p)
    p.set_defaults(func=_registers)

    p = sub.add_parser("teach", help="TEACH_REFERENCE: on the running daemon (the part in the gripper now) or --frame offline")
    p.add_argument("--config", default=str(DEFAULT_PATH), help=f"device config YAML (default {DEFAULT_PATH})")
    p.add_argument("--recipe", type=int, help="recipe to teach (loaded first if another is active); default the active one")
    p.add_argument("--frame", help="teach offline from this image file into the state folder, without the daemon")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the daemon's answer")
    add_json_flag(p)
    p.set_defaults(func=_teach)

    p = sub.add_parser("status", help="what the daemon's state folder says: recipe, last result, last rejected image")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--config", default=str(DEFAULT_PATH), help=f"device config YAML (default {DEFAULT_PATH})")
    where.add_argument("--state-dir", help="read this state folder instead of the config's")
    add_json_flag(p)
    p.set_defaults(func=_status)
    _add_bundle_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv, EXTRAS)


if __name__ == "__main__":
    raise SystemExit(main())
