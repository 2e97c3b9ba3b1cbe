"""The register map: addresses as DESIGN.md lists them, encodings byte by byte, word orders."""

import pytest

from service.modbus import registers as R

# DESIGN.md's table, copied by hand (not derived from the code under test)
DESIGN_ADDRESSES = {
    "CONTROL": 0, "RECIPE": 1, "CYCLE_TAG": 2, "STATUS": 100, "ERROR_CODE": 101, "ACTIVE_RECIPE": 102,
    "HEARTBEAT": 103, "ACQ_ID": 104, "RESULT_ID": 105, "RESULT_CODE": 106, "FAILED_PIN_COUNT": 107,
    "CYCLE_MS": 108, "DX_MM": 110, "DY_MM": 112, "DTHETA_DEG": 114, "MATCH_SCORE": 116, "WORST_PIN": 118,
    "CYCLE_TAG_ECHO": 120, "DX_I16": 122, "DY_I16": 123, "DTHETA_I16": 124, "DX_I32": 126, "DY_I32": 128,
    "DTHETA_I32": 130, "TEST_F32": 132, "TEST_U32": 134, "PIN_OK_0": 140, "PIN_OK_7": 147,
}


def test_addresses_match_the_design_table():
    for name, address in DESIGN_ADDRESSES.items():
        assert R.BY_NAME[name].address == address, name


def test_fields_do_not_overlap_and_stay_in_their_blocks():
    used = {}
    for f in R.FIELDS:
        for a in range(f.address, f.address + f.count):
            assert a not in used, f"{f.name} overlaps {used[a]} at {a}"
            used[a] = f.name
            assert R.PLC_BLOCK[0] <= a < R.PLC_BLOCK[1] or R.DEVICE_BLOCK[0] <= a < R.DEVICE_BLOCK[1]


def test_status_bits_match_the_design_table():
    assert [b.name for b in sorted(R.Status, key=int)] == [
        "READY", "TRIGGER_ACK", "BUSY", "RESULT_VALID", "DONE_TOGGLE", "ACCEPT", "ERROR", "RECIPE_DONE",
        "RECIPE_FAILED", "ONLINE", "CAMERA_OK", "MISSED_TRIGGER", "TEACH_DONE", "ACQUIRED",
    ]
    assert [int(b) for b in sorted(R.Status, key=int)] == [1 << i for i in range(14)]
    assert [int(b) for b in sorted(R.Control, key=int)] == [1, 2, 4, 8, 16]


@pytest.mark.parametrize(
    "name, value, big, little",
    [
        ("TEST_F32", 1.0, [0x3F80, 0x0000], [0x0000, 0x3F80]),
        ("TEST_U32", 0x01020304, [0x0102, 0x0304], [0x0304, 0x0102]),
        ("DX_MM", -2.5, [0xC020, 0x0000], [0x0000, 0xC020]),
        ("DX_I32", -1.234, [0xFFFF, 0xFB2E], [0xFB2E, 0xFFFF]),
    ],
)
def test_32_bit_words_in_both_orders(name, value, big, little):
    f = R.BY_NAME[name]
    assert R.encode(f, value, "big") == big
    assert R.encode(f, value, "little") == little
    assert R.decode(f, big, "big") == pytest.approx(value, abs=1e-6)
    assert R.decode(f, little, "little") == pytest.approx(value, abs=1e-6)


def test_scaled_16_bit_values_round_and_saturate():
    f = R.BY_NAME["DX_I16"]
    assert R.encode(f, 1.234) == [123]
    assert R.encode(f, -1.236) == [0x10000 - 124]
    assert R.decode(f, R.encode(f, -1.236)) == pytest.approx(-1.24)
    assert R.encode(f, 1000.0) == [0x7FFF]
    assert R.encode(f, -1000.0) == [0x8000]
    assert R.encode(R.BY_NAME["CYCLE_MS"], 70000.2) == [0xFFFF]


def test_pin_bitmap():
    words = R.pin_bitmap({0: True, 1: False, 17: True, 127: True, 128: True})
    assert words == [1, 2, 0, 0, 0, 0, 0, 0x8000]
    assert R.pins_from_bitmap(words) == [0, 17, 127]
