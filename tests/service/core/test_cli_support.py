"""The shared runner: a missing extra and argparse's own mistakes are one line (and one JSON object
with --json), exit 2; a module missing for another reason is a bug and keeps its traceback."""

import argparse
import importlib
import json

import pytest

from service.cli import main as device_main
from service.core.cli_support import add_json_flag, run

EXTRAS = {"frob": {"frobnicator": "pinspect_test_no_such_module"}}


def _parser(module: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tool")
    sub = parser.add_subparsers(metavar="COMMAND")
    p = sub.add_parser("go")
    p.add_argument("--count", type=int, default=1)
    add_json_flag(p)
    p.set_defaults(func=lambda args: importlib.import_module(module))
    return parser


def _error(capsys, code: int) -> tuple[str, str]:
    assert code == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    return lines[0], captured.out


def test_a_missing_module_of_an_extra_names_the_extra(capsys):
    line, out = _error(capsys, run(_parser("pinspect_test_no_such_module.sub"), ["go"], EXTRAS))
    assert line == ("tool: error: this command needs the 'frob' extra: pip install 'pinspect[frob]' "
                    "(no module named 'pinspect_test_no_such_module')")
    assert out == ""
    line, out = _error(capsys, run(_parser("pinspect_test_no_such_module"), ["go", "--json"], EXTRAS))
    assert json.loads(out) == {"ok": False, "error": line.removeprefix("tool: error: ")}


def test_a_module_outside_the_extras_is_a_bug_with_its_traceback():
    with pytest.raises(ModuleNotFoundError):
        run(_parser("pinspect_test_other_module"), ["go"], EXTRAS)


@pytest.mark.parametrize("argv, message", [(["go", "--count", "many"], "go: argument --count: invalid int value: 'many'"),
                                           (["go", "--bogus"], "unrecognized arguments: --bogus"),
                                           (["went"], "argument COMMAND: invalid choice: 'went'")])
def test_argparse_mistakes_are_one_line_and_json_with_json(capsys, argv, message):
    line, out = _error(capsys, run(_parser("json"), argv, EXTRAS))
    assert line.startswith("tool: error: ") and message in line and out == ""
    line, out = _error(capsys, run(_parser("json"), [*argv, "--json"], EXTRAS))
    assert json.loads(out)["ok"] is False and message in json.loads(out)["error"]


def test_the_device_cli_errors_in_json_on_stdout(capsys, tmp_path):
    line, out = _error(capsys, device_main(["bundle", "verify", str(tmp_path / "none.pinb"), "--json"]))
    assert json.loads(out) == {"ok": False, "error": f"{tmp_path / 'none.pinb'}: file not found"}
    assert line == f"pinspect: error: {tmp_path / 'none.pinb'}: file not found"


def test_a_reader_that_stops_early_gets_no_traceback():
    """``pinspect version --json | head -c 5``: the pipe closes before the report is written."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "version", "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before a byte is read
    with proc.stderr:
        err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0 and "Traceback" not in err and "BrokenPipe" not in err, err
