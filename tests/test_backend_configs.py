"""Every backend config takes its rig values as typed fields, filled from the rig by one
function."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from pydantic import TypeAdapter

from joint_calib.collect.backends import BACKENDS
from joint_calib.collect.backends.configs import BackendConfig, device_configs
from joint_calib.collect.backends.configuration_tle493d import TLE493DConfig
from joint_calib.errors import RigError
from joint_calib.rig import load_rig, rig_from_dict

RIGS = sorted((Path(__file__).resolve().parents[1] / "joint_calib" / "rigs").glob("*.toml"))
CONFIGS = sorted({b.config_class() for b in BACKENDS}, key=lambda c: c.__name__)


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("path", RIGS, ids=lambda p: p.stem)
def test_every_rig_field_of_every_backend_config_is_filled_from_the_rig(
    cls: type[BackendConfig], path: Path
):
    rig = load_rig(path)
    values = cls.rig_values(rig)
    # each field it declares from the rig, and nothing else, comes out filled and of its type
    assert set(values) == set(cls.shared)
    assert cls.shared, f"{cls.__name__} reads nothing from the rig"
    for name, value in values.items():
        info = cls.model_fields[name]
        assert info.is_required(), f"{cls.__name__}.{name} has a default the rig would hide"
        TypeAdapter(info.annotation).validate_python(value)
    # a rig field is never a table key: the table of a rig file cannot set it
    assert not set(cls.own_keys()) & set(cls.shared)
    if cls.table is None:
        return
    if getattr(rig, cls.kind).table(cls.table) is not None:
        assert not set(cls.from_rig(rig).table_dict()) & set(cls.shared)
    for key in cls.shared:
        data = rig.to_dict()
        data[cls.kind][cls.table] = {key: 1}
        with pytest.raises(
            RigError, match=rf"{re.escape(cls.where())}\.{key}: unknown key; it belongs"
        ):
            cls.from_rig(rig_from_dict(data))


def test_readout_mode_reaches_the_tle493d_config():
    for mode in ("12bit", "8bit"):
        d = load_rig("joint_calib/rigs/robot-shoulder-left.toml").to_dict()
        d["magnetic"]["readout_mode"] = mode
        for key in ("lsb_mT", "range_mT"):  # they follow the mode
            d["magnetic"].pop(key, None)
        rig = rig_from_dict(d)
        config = device_configs(rig).magnetic
        assert isinstance(config, TLE493DConfig)
        assert (config.readout_mode, config.lsb_mT) == (mode, rig.magnetic.lsb_mT)
