"""``pinspect bundle install|list|activate|rollback|remove|verify``: the device's bundle store."""

from __future__ import annotations

from service.cli.common import add_config_flag, needs_action
from service.core.cli_support import Report, add_json_flag
from service.daemon.config import DEFAULT_PATH, load_config


def _store(args):
    """The bundle store of ``--config`` (its ``bundles`` settings: trusted keys, ``allow_unsigned``, keep count),
    in ``--state-dir`` instead of the config's ``state.dir`` if given."""
    from service.bundle.store import store_for

    config = load_config(args.config)
    if args.state_dir:
        config = {**config, "state": {**config["state"], "dir": args.state_dir}}
    return store_for(config)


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


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    bundle = sub.add_parser("bundle", help="the device's bundle store: install, list, activate, rollback, remove, verify")
    commands = bundle.add_subparsers(metavar="ACTION")
    needs_action(bundle, commands)

    def action(name, func, help):
        p = commands.add_parser(name, help=help)
        add_config_flag(p)
        p.add_argument("--state-dir", help="use this state folder's store instead of the config's")
        add_json_flag(p)
        p.set_defaults(func=func)
        return p

    p = action("install", _bundle_install, "verify a bundle and add it to the store (the first of a part becomes active)")
    p.add_argument("file", help="part bundle (.pinb)")
    p.add_argument("--activate", action="store_true", help="make it the part's active version")
    p.add_argument("--host", help="install on this device instead, through the system's scp and ssh")
    action("list", _bundle_list, "installed parts and versions, the active one marked")
    for name, func, help in (
        ("activate", _bundle_activate, "make an installed version active (the daemon takes it before its next trigger)"),
        ("remove", _bundle_remove, "delete an installed version (never the active one)"),
    ):
        p = action(name, func, help)
        p.add_argument("part")
        p.add_argument("version", type=int)
    p = action("rollback", _bundle_rollback, "activate the newest installed version older than the active one")
    p.add_argument("part")
    p = action("verify", _bundle_verify, "check a bundle file: names, sizes, checksums, schema, signature")
    p.add_argument("file", help="part bundle (.pinb)")
