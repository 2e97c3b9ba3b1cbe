"""``pinspect-setup parts list|export``: the procedural sample parts."""

from __future__ import annotations

from service.core.cli_support import Report, add_json_flag


def _parts_list(args) -> Report:
    from setup_tools.parts import describe_parts

    rows = describe_parts()
    text = "\n".join(f"{r['name']:<14} {r['pins']:>3} pins  {r['triangles']:>6} tris  {r['description']}" for r in rows)
    return Report({"parts": rows}, text)


def _parts_export(args) -> Report:
    from setup_tools.cad.export import export_mesh
    from setup_tools.parts import make_part

    part = make_part(args.name)
    out = export_mesh(part, args.output)
    return Report(
        {"part": part.name, "file": str(out), "pins": part.pin_count, "triangles": int(len(part.faces))},
        f"wrote {out} ({part.name}: {part.pin_count} pins, {len(part.faces)} triangles)",
    )


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect-setup`` sub-parser."""
    parts = sub.add_parser("parts", help="the procedural sample parts (list / export as CAD)")
    psub = parts.add_subparsers(metavar="ACTION")
    p = psub.add_parser("list", help="list the procedural parts")
    add_json_flag(p)
    p.set_defaults(func=_parts_list)
    p = psub.add_parser("export", help="write a procedural part as CAD (.step .stl .ply .obj .glb)")
    p.add_argument("name", help="part name, e.g. led5mm (see 'parts list')")
    p.add_argument("-o", "--output", required=True, help="output file; the extension picks the format")
    add_json_flag(p)
    p.set_defaults(func=_parts_export)
