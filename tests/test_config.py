import dataclasses

import pytest
import yaml

from cam4docc.config import ConfigError, GridConfig, load_config, save_config, to_dict


@dataclasses.dataclass
class Inner:
    voxel_channels: int = 64
    name: str = "resnet"


@dataclasses.dataclass
class Outer:
    model: Inner = dataclasses.field(default_factory=Inner)
    grid: GridConfig = dataclasses.field(default_factory=GridConfig)
    lr: float = 3e-4
    cameras: tuple[str, ...] = ("CAM_FRONT",)


def test_defaults_yaml_base_and_overrides(tmp_path):
    (tmp_path / "base.yaml").write_text("lr: 0.001\nmodel: {name: tiny}\n")
    (tmp_path / "child.yaml").write_text("base: base.yaml\nmodel: {voxel_channels: 16}\n")
    cfg = load_config(Outer, tmp_path / "child.yaml", ["model.voxel_channels=32", "cameras=[A, B]"])
    assert cfg.lr == 0.001 and cfg.model.name == "tiny" and cfg.model.voxel_channels == 32
    assert cfg.cameras == ("A", "B") and cfg.grid.voxel_size == 0.2
    saved = save_config(cfg, tmp_path / "run" / "config.yaml")
    assert load_config(Outer, saved) == cfg
    assert yaml.safe_load(saved.read_text()) == to_dict(cfg)


def test_unknown_keys_and_bad_types_fail_loudly(tmp_path):
    with pytest.raises(ConfigError, match="model.voxel_chanels"):
        load_config(Outer, None, ["model.voxel_chanels=3"])
    with pytest.raises(ConfigError, match="model.voxel_channels: expected an integer"):
        load_config(Outer, None, ["model.voxel_channels=abc"])
    with pytest.raises(ConfigError, match="no such file"):
        load_config(Outer, tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="key.sub=value"):
        load_config(Outer, None, ["lr"])


def test_load_section(tmp_path):
    from cam4docc.config import load_section

    (tmp_path / "exp.yaml").write_text("model: {name: tiny}\nother: 1\n")
    inner = load_section(Inner, tmp_path / "exp.yaml", "model", ["model.voxel_channels=8", "lr=1"])
    assert inner == Inner(voxel_channels=8, name="tiny")


def test_float_fields_accept_yaml_exponent_strings():
    assert load_config(Outer, None, ["lr=3e-4"]).lr == 3e-4
    with pytest.raises(ConfigError, match="lr: expected a number"):
        load_config(Outer, None, ["lr=fast"])


@pytest.mark.parametrize("override, key", [
    ("lr=.inf", "lr"), ("lr=-.inf", "lr"), ("lr=.nan", "lr"), ("lr=nan", "lr"), ("lr=1e999", "lr"),
    ("grid.voxel_size=.nan", "grid.voxel_size"), ("grid.lower=[0, .inf, 0]", r"grid.lower\[1\]"),
])
def test_non_finite_numbers_are_refused_naming_the_key(override, key):
    """S10 (docs/failure-modes.md): no option means anything at NaN or infinity."""
    with pytest.raises(ConfigError, match=rf"^{key}: must be a finite number, got -?(inf|nan)$"):
        load_config(Outer, None, [override])


def test_an_optional_number_gives_its_own_message():
    @dataclasses.dataclass
    class Budget:
        minutes: float | None = None

    assert load_config(Budget, None, ["minutes=null"]).minutes is None
    with pytest.raises(ConfigError, match=r"^minutes: expected a number, got 'soon'$"):
        load_config(Budget, None, ["minutes=soon"])
