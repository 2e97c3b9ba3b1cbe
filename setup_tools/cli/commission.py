"""``pinspect-setup commission``: the next bundle version, learned from the cell's own frames of good parts."""

from __future__ import annotations

from service.core.cli_support import Report, add_json_flag


def _commission(args) -> Report:
    from setup_tools.build.bundle_builder import load_signing_key
    from setup_tools.commission.next_bundle import commission_bundle

    key = load_signing_key(args.sign_key) if args.sign_key else None
    r = commission_bundle(args.bundle, args.images, args.output, signing_key=key)
    b, a = r["before"], r["after"]
    lines = [f"wrote {r['bundle']} ({r['part_id']} v{r['version']} from v{r['from_version']}"
             f"{', signed' if r['signed'] else ''}; {r['frames_used']} of {r['frames']} frames used, {r['seconds']:.1f} s)"]
    lines += [f"  left out {e['frame']}: {e['reason']}" for e in r["excluded"]]
    lines += ["changed:"] + [f"  {c}" for c in r["changes"]]
    lines.append(f"on the used frames: accepted {b['accepted']}/{b['frames']} before, {a['accepted']}/{a['frames']} after")
    return Report(r, "\n".join(lines))


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect-setup`` sub-parser."""
    p = sub.add_parser("commission", help="learn the cell's look from frames of good parts: the next bundle version")
    p.add_argument("bundle", help="the bundle to commission (.pinb)")
    p.add_argument("images", help="folder of frames of straight parts as the robot presents them "
                                  "(NAME.png; several views: NAME.png + NAME.viewK.png)")
    p.add_argument("-o", "--output", required=True, help="the commissioned bundle to write (.pinb)")
    p.add_argument("--sign-key", help="ed25519 private key file (hex from 'keygen', or PEM) to sign the bundle")
    add_json_flag(p)
    p.set_defaults(func=_commission)
