import pytest

from service.core.config_schema import ConfigError, ListOf, Section, Value, parse, positive

SCHEMA = Section(
    {
        "camera": Section({"fx": Value("number", check=positive), "dist": Value("vector", lambda: [0.0] * 5)}),
        "mode": Value("str", "front", choices=("front", "backlight")),
        "poses": ListOf(Section({"name": Value("str"), "m": Value("matrix", None, length=2)}), default=None),
    }
)


def test_defaults_filled_and_numbers_converted():
    d = parse("camera: {fx: 1733}\n", SCHEMA)
    assert d == {"camera": {"fx": 1733.0, "dist": [0.0] * 5}, "mode": "front", "poses": None}


@pytest.mark.parametrize(
    "text, message",
    [
        ("camera:\n  fx: abc\n", "cell.yaml:2: camera.fx: expected a number, got 'abc'"),
        ("camera:\n  fx: 1\n  fz: 2\n", "cell.yaml:3: camera.fz: unknown key"),
        ("mode: front\n", "cell.yaml:1: camera: missing required section"),
        ("camera: {}\n", "cell.yaml:1: camera.fx: missing required key"),
        ("camera: {fx: -1}\n", "camera.fx: must be > 0, got -1.0"),
        ("camera: {fx: 1}\nmode: side\n", "cell.yaml:2: mode: expected one of front, backlight, got 'side'"),
        ("camera: {fx: 1}\nposes:\n  - {name: a, m: [[1, 0]]}\n", "cell.yaml:3: poses[0].m: expected a 2x2 matrix"),
        ("camera: {fx: 1}\ncamera: {fx: 2}\n", "cell.yaml:2: camera: duplicate key"),
        ("camera: [1\n", "cell.yaml:2: not valid YAML"),
    ],
)
def test_errors_name_file_line_and_key(text, message):
    with pytest.raises(ConfigError) as e:
        parse(text, SCHEMA, source="cell.yaml")
    assert message in str(e.value)
    assert "\n" not in str(e.value)
