"""The lab config: twin/lab.toml is complete and loads as written; a bad file is an error
that names the key."""

import tomllib

import pytest
from conftest import REPO

from twin import config
from twin.config import ConfigError

LAB = REPO / "twin" / "lab.toml"


def keys(d, prefix=""):
    out = set()
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out |= keys(v, name + ".")
        elif k == "lights":
            for i, light in enumerate(v):
                out |= keys(light, f"lights[{i}].")
        else:
            out.add(name)
    return out


def test_lab_toml_loads_as_written():
    data = tomllib.loads(LAB.read_text())
    assert config.load(LAB) == config.from_dict(data)


def test_lab_toml_sets_every_key():
    data = tomllib.loads(LAB.read_text())
    want = {k for k in keys(config.DEFAULTS) if not k.startswith("lights[")}
    missing = want - keys(data)
    assert not missing, f"lab.toml lacks {sorted(missing)}"
    assert data["lights"], "lab.toml has no lights"
    for i, light in enumerate(data["lights"]):
        assert set(light) == set(config.LIGHT_DEFAULTS), f"lights[{i}]"


def test_defaults_are_valid():
    c = config.load(None)
    assert c["cameras"]["base"]["width"] == 64


@pytest.mark.parametrize("text, key", [
    ("[physics]\nfrobnicate = 1\n", "physics.frobnicate"),
    ("[render]\nrate_hz = \"fast\"\n", "render.rate_hz"),
    ("[render]\nrate_hz = 0.0\n", "render.rate_hz"),
    ("[render]\njpeg_quality = 90.5\n", "render.jpeg_quality"),
    ("[render]\nshadows = 1\n", "render.shadows"),
    ("[cameras.base]\npos_offset_m = [0.0, 0.0]\n", "cameras.base.pos_offset_m"),
    ("[cameras.wrist]\nwidth = 4\n", "cameras.wrist.width"),
    ("[cameras.side]\nwidth = 64\n", "cameras.side"),
    ("[gripper]\nforce_min_n = 200.0\n", "gripper.force_min_n"),
    ("[materials]\ntable_style = \"marble\"\n", "materials.table_style"),
    ("[colour.shift]\nred = [1.0, 1.0]\n", "colour.shift.red"),
    ("[[lights]]\nintensity = \"bright\"\n", "lights[0].intensity"),
    ("[[lights]]\nname = \"a\"\n[[lights]]\nwattage = 60\n", "lights[1].wattage"),
    ("seed = -1\n", "seed"),
    ("physics = 3\n", "physics"),
])
def test_a_bad_value_names_its_key(text, key):
    with pytest.raises(ConfigError) as e:
        config.from_toml_str(text)
    assert key in str(e.value)


def test_toml_syntax_error_is_a_config_error():
    with pytest.raises(ConfigError, match="TOML"):
        config.from_toml_str("[render\nrate_hz = 3\n")


def test_a_partial_file_keeps_the_other_defaults():
    c = config.from_toml_str("[render]\nnoise_std = 0.0\n")
    assert c["render"]["noise_std"] == 0.0
    assert c["render"]["rate_hz"] == config.DEFAULTS["render"]["rate_hz"]
    assert c["lights"] == config.DEFAULTS["lights"]
