import json

import pytest

from nbs_jax.config import (
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    load_config_json,
    parse_resolution,
    save_config,
)
from nbs_jax.errors import ConfigError


def test_all_configs_load():
    for name in ["nbs_vitl_966x546", "nbs_vitl_1932x1330", "nbs_tiny", "nbs_small", "nbs_base"]:
        config = load_config(name)
        h, w = config.resolution
        assert h % config.model.patch_size == 0 and w % config.model.patch_size == 0


def test_overrides_keep_types():
    c = load_config(
        "nbs_tiny",
        [
            "model.pos_grid=20",
            "model.layerscale_init=1",
            "model.attention=blocked",
            "model.remat=true",
            "resolution=(28, 42)",
            "model.attention_schedule=(1, 3)",
        ],
    )
    assert c.model.pos_grid == 20
    assert isinstance(c.model.layerscale_init, float)
    assert c.model.attention == "blocked" and c.model.remat is True
    assert c.resolution == (28, 42)
    assert c.model.attention_schedule == (1, 3)


@pytest.mark.parametrize(
    "override,match",
    [
        ("model.sise=B", "unknown config key 'model.sise'.*size"),
        ("modle.size=B", "unknown config key 'modle'"),
        ("model.pos_grid=big", "model.pos_grid"),
        ("model=3", "section"),
        ("model.size", "key=value"),
    ],
)
def test_bad_overrides_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config("nbs_tiny", [override])


def test_unknown_key_in_file_is_an_error(tmp_path):
    path = tmp_path / "bad.py"
    path.write_text(
        "from nbs_jax.config import base_config\n"
        "def get_config():\n"
        "    c = base_config()\n    c.lock()\n    c.model.sise = 'B'\n    return c\n"
    )
    with pytest.raises(ConfigError, match="sise"):
        load_config(path)


def test_missing_config_lists_known_ones():
    with pytest.raises(ConfigError, match="nbs_tiny"):
        load_config("no_such_config")


def test_json_round_trip(tmp_path):
    c = load_config("nbs_small", ["model.attention=blocked"])
    save_config(c, tmp_path / "config.json")
    back = load_config_json(tmp_path / "config.json")
    assert config_to_dict(back) == config_to_dict(c)
    assert json.loads((tmp_path / "config.json").read_text())["model"]["size"] == "S"
    assert config_from_dict(config_to_dict(c)).model.decoder.out_channels == (48, 96, 192, 384)
    with pytest.raises(ConfigError):
        apply_overrides(back, ["model.nope=1"])


def test_parse_resolution():
    assert parse_resolution("546x966") == (546, 966)
    assert parse_resolution((28, 42)) == (28, 42)
    with pytest.raises(ConfigError):
        parse_resolution("546by966")
