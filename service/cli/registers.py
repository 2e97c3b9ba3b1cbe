"""``pinspect registers``: the Modbus register map (from ``service/modbus/registers.py``)."""

from __future__ import annotations

from service.core.cli_support import Report, add_json_flag


def _registers(args) -> Report:
    from service.modbus import register_table as table

    rows = table.rows()
    text = table.csv_text() if args.csv else table.markdown() if args.markdown else table.text()
    return Report({"registers": rows}, text)


def add_commands(sub) -> None:
    """Register this group's commands on the ``pinspect`` sub-parser."""
    p = sub.add_parser("registers", help="the Modbus register map (from service/modbus/registers.py)")
    form = p.add_mutually_exclusive_group()
    form.add_argument("--csv", action="store_true", help="as CSV (address, count, name, access, type, scale, unit, content)")
    form.add_argument("--markdown", action="store_true", help="as the table in docs/integrator.md")
    add_json_flag(p)
    p.set_defaults(func=_registers)
