"""The backend registry is discovered, and a backend defined anywhere is one config class: the rig
accepts its name and keeps its table, the hardware layer checks both against the registry."""

from __future__ import annotations

import importlib
import pkgutil
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from pydantic import Field

from joint_calib.collect import backends
from joint_calib.collect.backends import BACKENDS, backend
from joint_calib.collect.backends.configs import (
    BackendConfig,
    check_rig,
    device_configs,
    register,
    rig_field,
)
from joint_calib.collect.backends.ticker import Ticker
from joint_calib.collect.devices import Clock, MagneticSource, SimClock
from joint_calib.collect.factory import make_device
from joint_calib.collect.log_format import MagneticBatch
from joint_calib.errors import RigError
from joint_calib.rig import load_rig
from tests.helpers import cli

ROBOT_RIG = Path("joint_calib/rigs/robot-shoulder-left.toml")


class HoldConfig(BackendConfig):
    """``[magnetic.hold]``: every sensor reads the same field, for ever."""

    kind = "magnetic"
    name = "test-hold"
    device = f"{__name__}:HoldMagneticSource"
    table = "hold"
    summary = "a field held constant (a test's backend)"

    sensor_ids: tuple[int, ...] = rig_field(lambda rig: tuple(rig.magnetic.sensor_ids))
    rate_hz: float = rig_field(lambda rig: rig.magnetic.rate_hz)

    field_mT: tuple[float, float, float] = Field(description="what every sensor reads, mT")


class HoldMagneticSource(MagneticSource):
    def __init__(self, config: HoldConfig, clock: Clock):
        super().__init__()
        self.cfg, self.ticker = config, Ticker(clock, config.rate_hz)
        self.rate_hz, self.sensor_ids = config.rate_hz, list(config.sensor_ids)

    def read(self) -> MagneticBatch:
        t = np.array([self.ticker.wait()], dtype=np.int64)
        n = len(self.sensor_ids)
        field = np.tile(np.asarray(self.cfg.field_mT, np.float32), (1, n, 1))
        return MagneticBatch(t, t.copy(), field, np.zeros((1, n), np.uint32))


@pytest.fixture
def hold() -> Iterator[None]:
    entry = register(HoldConfig)
    try:
        yield
    finally:
        BACKENDS.remove(entry)


def _rig(tmp_path: Path, edit: Any = None) -> Path:
    data = tomllib.loads(ROBOT_RIG.read_text())
    del data["magnetic"]["i2c"]
    data["magnetic"]["source"] = "test-hold"
    data["magnetic"]["hold"] = {"field_mT": [1.0, -2.0, 3.5]}
    if edit is not None:
        edit(data)
    path = tmp_path / "rig.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def test_every_config_class_of_the_package_is_registered() -> None:
    found = set()
    for info in pkgutil.iter_modules(backends.__path__):
        if info.name.startswith("configuration_"):
            module = importlib.import_module(f"{backends.__name__}.{info.name}")
            found |= {
                v
                for v in vars(module).values()
                if isinstance(v, type) and issubclass(v, BackendConfig) and hasattr(v, "name")
            }
    assert found and found == {b.config for b in BACKENDS}
    for b in BACKENDS:
        assert backend(b.kind, b.name) is b
        assert issubclass(b.device_class(), object) and b.device == b.config.device


def test_a_backend_defined_in_a_test_is_a_rig_choice(hold, tmp_path, capsys) -> None:
    path = _rig(tmp_path)
    rig = load_rig(path)  # the rig never asks which backends exist
    assert rig.magnetic.table("hold") == {"field_mT": [1.0, -2.0, 3.5]}
    configs = device_configs(rig, source=path)
    assert isinstance(configs.magnetic, HoldConfig)
    assert configs.magnetic.field_mT == (1.0, -2.0, 3.5)
    assert configs.magnetic.rate_hz == rig.magnetic.rate_hz
    assert set(configs.tables) == {"magnetic.hold", "robot.rosbridge"}
    # its device reads at the rig's rate
    source = make_device(configs.magnetic, SimClock(0))
    assert isinstance(source, HoldMagneticSource)
    with source:
        batches = [source.read() for _ in range(3)]
    times = np.concatenate([b.log_time_ns for b in batches])
    assert np.all(np.diff(times) == round(1e9 / rig.magnetic.rate_hz))
    np.testing.assert_array_equal(batches[-1].field_mT[0, 2], [1.0, -2.0, 3.5])
    # `joint-calib rig` validates and prints its table, and the printout is the same rig
    printed = cli(capsys, "rig", path)
    assert printed.code == 0 and "[magnetic.hold]" in printed.out
    assert "field_mT = [1.0, -2.0, 3.5]" in printed.out
    again = tmp_path / "again.toml"
    again.write_text(printed.out)
    assert check_rig(load_rig(again))[0] == check_rig(rig)[0]


def test_the_registry_decides_names_and_tables(hold, tmp_path) -> None:
    def name(d):
        d["magnetic"]["source"] = "tset-hold"

    with pytest.raises(RigError) as err:
        device_configs(load_rig(p := _rig(tmp_path, name)), source=p)
    names = sorted(b.name for b in BACKENDS if b.kind == "magnetic")  # test-hold among them
    assert "test-hold" in names and "tle493d-i2c" in names
    choices = ", ".join(repr(n) for n in ["sim", "import", *names[:-1]])
    assert str(err.value) == (
        f"{p}: magnetic.source: unknown source 'tset-hold'; expected {choices} or {names[-1]!r}"
    )

    def table(d):
        d["magnetic"]["held"] = {"field_mT": [0, 0, 0]}

    with pytest.raises(RigError) as err:
        device_configs(load_rig(p := _rig(tmp_path, table)), source=p)
    tables = sorted(b.config.where() for b in BACKENDS if b.kind == "magnetic" and b.config.table)
    assert "magnetic.hold" in tables and "magnetic.i2c" in tables
    assert str(err.value) == (
        f"{p}: magnetic.held: unknown key; no registered backend reads a [magnetic.held] table "
        f"(the tables of [magnetic]: {', '.join(f'[{t}]' for t in tables)})"
    )

    def no_table(d):
        del d["magnetic"]["hold"]

    with pytest.raises(RigError) as err:
        device_configs(load_rig(p := _rig(tmp_path, no_table)), source=p)
    assert str(err.value) == (
        f'{p}: magnetic: source "test-hold" needs a [magnetic.hold] table (field_mT)'
    )

    def bad_value(d):
        d["magnetic"]["hold"]["field_mT"] = [1.0, 2.0]

    with pytest.raises(RigError, match=r"magnetic\.hold\.field_mT"):
        device_configs(load_rig(p := _rig(tmp_path, bad_value)), source=p)

    def scalar_typo(d):  # only a table is kept for a backend: a misspelt key is refused at once
        d["magnetic"]["rate_hzz"] = 65.0

    with pytest.raises(RigError, match=r"magnetic\.rate_hzz: unknown key; check the spelling"):
        load_rig(_rig(tmp_path, scalar_typo))


def test_without_its_registration_the_name_is_unknown(tmp_path) -> None:
    path = _rig(tmp_path)
    load_rig(path)
    with pytest.raises(RigError, match="unknown source 'test-hold'"):
        device_configs(load_rig(path), source=path)


def test_register_refuses_a_clash_or_an_incomplete_backend(hold) -> None:
    class Again(HoldConfig):
        pass  # same name, same table

    class Own(HoldConfig):
        name = "sim"

    class Nameless(BackendConfig):
        kind = "magnetic"

    for cls, why in ((Again, "clashes"), (Own, "own"), (Nameless, "name")):
        with pytest.raises(TypeError, match=why):
            register(cls)
    assert sum(b.config is HoldConfig for b in BACKENDS) == 1
