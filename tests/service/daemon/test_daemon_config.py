"""The device config: the shipped example validates; mistakes are one line with file:line: key."""

from pathlib import Path

import pytest

from service.core.config_schema import ConfigError
from service.daemon.config import load_config

EXAMPLE = Path(__file__).parents[3] / "deploy" / "pinspect.example.yaml"


def test_example_config_is_valid():
    cfg = load_config(EXAMPLE)
    assert cfg["modbus"]["port"] == 502 and cfg["modbus"]["word_order"] == "big" and cfg["modbus"]["rtu"] is None
    assert cfg["camera"]["source"] == "depthai" and cfg["camera"]["depthai"]["focus"] == 130
    assert [r["number"] for r in cfg["recipes"]] == [1, 2] and cfg["startup_recipe"] == 1
    assert cfg["timeouts"] == {"grab_s": 2.0, "inspect_s": 2.0, "recipe_load_s": 30.0}


def test_minimal_config_defaults_and_relative_paths(tmp_path):
    p = tmp_path / "etc" / "pinspect.yaml"
    p.parent.mkdir()
    p.write_text("camera: {source: replay, path: set}\nrecipes:\n  - {number: 4, bundle: b/led.pinb}\n")
    cfg = load_config(p)
    assert cfg["camera"]["path"] == str(p.parent.resolve() / "set")
    assert cfg["recipes"][0]["bundle"] == str(p.parent.resolve() / "b" / "led.pinb")
    assert cfg["modbus"] == {"host": "127.0.0.1", "port": 502, "unit_id": 1, "accept_unit_ids": [255],
                             "write_allow": ["127.0.0.1", "::1"], "read_allow": [],
                             "max_connections": 16, "max_connections_per_source": 4, "idle_timeout_s": 60.0,
                             "word_order": "big", "rtu": None}
    assert cfg["teach"] == {"max_offset_mm": 1.0, "max_offset_deg": 2.0}
    assert cfg["heartbeat_ms"] == 250 and cfg["startup_recipe"] == 0 and cfg["state"]["keep_rejected"] is True


@pytest.mark.parametrize(
    "text, message",
    [
        ("camera: {source: replay, path: x}\nmodbus:\n  port: 70000\n", "pinspect.yaml:3: modbus.port: must be a TCP port"),
        ("camera: {source: replay, path: x}\nmodbus: {port: 0}\n", "pinspect.yaml:2: modbus.port: must be a TCP port 1..65535, got 0"),
        ("camera: {source: replay, path: x}\nmodbus: {unit_id: 0}\n", "pinspect.yaml:2: modbus.unit_id: must be a Modbus unit id 1..255"),
        ("camera: {source: replay, path: x}\nmodbus:\n  write_allow: [10.0.0.300]\n",
         "pinspect.yaml:3: modbus.write_allow[0]: must be an IP address or network"),
        ("camera: {source: replay, path: x}\nmodbus: {max_connections: 0}\n", "modbus.max_connections: must be 1..1024"),
        ("camera: {source: replay, path: x}\nteach: {max_offset_mm: -1}\n", "pinspect.yaml:2: teach.max_offset_mm:"),
        ("camera: {source: replay, path: x}\nmodbus: {word_order: middle}\n",
         "pinspect.yaml:2: modbus.word_order: expected one of big, little"),
        ("camera: {source: usb}\n", "pinspect.yaml:1: camera.source: expected one of replay, folder, depthai"),
        ("camera: {source: replay, path: x}\ntimeout: {grab_s: 1}\n", "pinspect.yaml:2: timeout: unknown key"),
        ("camera: {source: replay, path: x}\nmodbus:\n  rtu: {baudrate: 9600}\n", "pinspect.yaml:3: modbus.rtu.port: missing required key"),
        ("camera: {source: depthai, depthai: {focus: 300}}\n", "pinspect.yaml:1: camera.depthai.focus: must be 0..255"),
        ("camera: {source: replay}\n", "camera.path: required for the replay source"),
        ("camera: {source: replay, path: x}\nrecipes: [{number: 1, bundle: a}, {number: 1, bundle: b}]\n",
         "recipes[1].number: recipe 1 is listed twice"),
        ("camera: {source: replay, path: x}\nstartup_recipe: 3\n", "startup_recipe: 3 is not in recipes"),
        ("camera: {source: replay, path: x}\nmore_cameras: [{source: replay, path: y}]\n",
         "more_cameras[0].id: camera 'cam0' is listed twice"),
        ("camera: {source: replay, path: x}\nmore_cameras: [{id: cam1, source: folder}]\n",
         "more_cameras[0].path: required for the folder source"),
    ],
)
def test_mistakes_name_file_line_and_key(tmp_path, text, message):
    p = tmp_path / "pinspect.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert message in str(e.value) and "\n" not in str(e.value)
