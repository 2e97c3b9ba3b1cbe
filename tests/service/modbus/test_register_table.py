"""`pinspect registers` and the register table of docs/integrator.md: both come from service/modbus/registers.py."""

import csv
import io
import json
from pathlib import Path

from service.cli import main
from service.modbus import register_table
from service.modbus import registers as R
from service.vision.result import ResultCode

INTEGRATOR_DOC = Path(__file__).parents[3] / "docs" / "integrator.md"


def test_registers_csv_is_the_register_module(capsys):
    assert main(["registers", "--csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert [r["name"] for r in rows] == [f.name for f in sorted(R.FIELDS, key=lambda f: f.address)]
    for r in rows:
        f = R.BY_NAME[r["name"]]
        assert (int(r["address"]), int(r["count"]), r["type"], float(r["scale"]), r["unit"]) == (
            f.address, f.count, f.kind, f.scale, f.unit)
        assert r["access"] == ("PLC writes" if R.PLC_BLOCK[0] <= f.address < R.PLC_BLOCK[1] else "device")
        assert r["content"].startswith(f.doc)
    by_name = {r["name"]: r["content"] for r in rows}
    assert all(f"b{int(b).bit_length() - 1} {b.name}" in by_name["STATUS"] for b in R.Status)  # ACQUIRED too
    assert "b13 ACQUIRED" in by_name["STATUS"]
    assert all(f"{int(c)} {c.name}" in by_name["RESULT_CODE"] for c in ResultCode)
    assert "7 INTERNAL_ERROR" in by_name["RESULT_CODE"]
    assert all(f"{int(c)} {c.name}" in by_name["ERROR_CODE"] for c in R.ErrorCode)


def test_registers_json_and_text(capsys):
    assert main(["registers", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["registers"] == register_table.rows()
    assert main(["registers"]) == 0
    text = capsys.readouterr().out
    assert len(text.strip().splitlines()) == len(R.FIELDS) and "TEST_F32" in text


def test_the_doc_table_is_the_generated_one():
    table = register_table.doc_table(INTEGRATOR_DOC.read_text())
    assert table, f"docs/integrator.md has no register table between {register_table.TABLE_BEGIN!r} and its end marker"
    assert table == register_table.markdown(), \
        "docs/integrator.md's register table is stale: paste `pinspect registers --markdown`"
