"""The handshake state machine on its own (no network): edges, atomic bit changes, refusals."""

import pytest

from service.modbus.handshake import Command, RegisterImage
from service.modbus.registers import Control, ErrorCode, Status
from service.vision.result import InspectionResult, PinVerdict, ResultCode


@pytest.fixture
def img():
    commands = []
    image = RegisterImage(on_command=lambda c, a: commands.append((c, a)))
    image.commands = commands
    image.set_online(True)
    return image


def test_online_and_test_values(img):
    assert img.status == Status.ONLINE | Status.READY
    assert img.regs[132:136] == [0x3F80, 0, 0x0102, 0x0304]


def test_trigger_sets_ack_and_busy_in_the_same_request_and_latches_the_tag(img):
    img.plc_write(2, [0, 42])
    img.regs[100] |= Status.RESULT_VALID  # a previous, unacknowledged result
    assert img.plc_write(0, [Control.TRIGGER])
    assert img.status == Status.ONLINE | Status.TRIGGER_ACK | Status.BUSY
    [(command, args)] = img.commands
    assert command is Command.TRIGGER and args["tag"] == 42


def test_result_publication_then_ack(img):
    img.plc_write(0, [Control.TRIGGER])
    pins = (PinVerdict(0, True), PinVerdict(1, False), PinVerdict(2, True))
    result = InspectionResult(ResultCode.PIN_DEFECT, correction_dx_mm=0.25, correction_dy_mm=-1.5, correction_dtheta_deg=2.0, pins=pins)
    assert img.publish_result(result, tag=7, cycle_ms=12.4) == 1
    s = img.status
    assert Status.RESULT_VALID in s and Status.DONE_TOGGLE in s and Status.READY in s
    assert Status.BUSY not in s and Status.ACCEPT not in s
    assert img.get("RESULT_CODE") == 2 and img.get("FAILED_PIN_COUNT") == 1 and img.get("CYCLE_MS") == 12
    assert img.get("DY_MM") == -1.5 and img.get("DY_I16") == pytest.approx(-1.5) and img.get("DY_I32") == pytest.approx(-1.5)
    assert img.get("CYCLE_TAG_ECHO") == 7
    assert img.regs[140] == 0b101
    img.plc_write(0, [0])
    assert Status.TRIGGER_ACK not in img.status and Status.RESULT_VALID in img.status
    img.plc_write(0, [Control.RESULT_ACK])
    assert Status.RESULT_VALID not in img.status
    img.plc_write(0, [0])
    img.plc_write(0, [Control.TRIGGER])
    img.publish_result(InspectionResult(ResultCode.ACCEPT), tag=8, cycle_ms=1)
    assert Status.DONE_TOGGLE not in img.status and Status.ACCEPT in img.status


def test_trigger_while_busy_is_missed_and_clear_error_resets(img):
    img.plc_write(0, [Control.TRIGGER])
    img.plc_write(0, [0])
    img.plc_write(0, [Control.TRIGGER])
    assert Status.MISSED_TRIGGER in img.status and len(img.commands) == 1
    img.set_error(ErrorCode.CAMERA_FAULT)
    img.plc_write(0, [Control.CLEAR_ERROR])
    assert not img.status & (Status.MISSED_TRIGGER | Status.ERROR) and img.get("ERROR_CODE") == 0


def test_recipe_load_while_busy_fails_at_once(img):
    img.plc_write(0, [Control.TRIGGER])
    img.plc_write(0, [Control.TRIGGER | Control.RECIPE_LOAD])
    assert Status.RECIPE_FAILED in img.status and img.get("ERROR_CODE") == ErrorCode.DEVICE_BUSY
    img.plc_write(0, [Control.TRIGGER])
    assert Status.RECIPE_FAILED not in img.status


def test_recipe_load_done_and_dropped(img):
    img.plc_write(0, [Control.RECIPE_LOAD, 3])
    [(command, args)] = img.commands
    assert command is Command.RECIPE_LOAD and args["recipe"] == 3
    assert Status.BUSY in img.status and Status.READY not in img.status
    img.recipe_loaded(3)
    assert Status.RECIPE_DONE in img.status and img.get("ACTIVE_RECIPE") == 3 and Status.READY in img.status
    img.plc_write(0, [0])
    assert Status.RECIPE_DONE not in img.status


@pytest.mark.parametrize("address, values", [(100, [1]), (4, [0, 0]), (5, [1]), (2, [])])
def test_writes_outside_the_plc_block_are_refused(img, address, values):
    before = list(img.regs)
    assert not img.plc_write(address, values)
    assert img.regs == before


def test_offline_device_misses_triggers(img):
    img.set_online(False)
    img.plc_write(0, [Control.TRIGGER])
    assert img.commands == [] and Status.MISSED_TRIGGER in img.status and Status.READY not in img.status


def test_only_the_modbus_edge_imports_pymodbus():
    import subprocess
    import sys

    code = (
        "import sys, service.daemon.app, service.cli, service.daemon.state, service.cameras, service.modbus.handshake;"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('pymodbus', 'setup_tools', 'depthai')];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
