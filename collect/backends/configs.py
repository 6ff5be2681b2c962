"""Each hardware backend's config: its own rig table, validated by the backend, not by the rig.

A rig names a backend by its source (``magnetic.source = "tle493d-i2c"``) and carries the backend's
table (``[magnetic.i2c]``) as written; which names and tables exist only this layer knows.
:class:`BackendConfig` is the base of the config class each backend keeps beside its code
(``configuration_<backend>.py``, as LeRobot's cameras do): the fields of its table, plus the few
values it takes from the rest of the rig, each a typed field declared with :func:`rig_field` and
the rig attribute it reads (``sensor_ids: tuple[int, ...] = rig_field(lambda rig:
rig.magnetic.sensor_ids)``), so a misspelt or mistyped one is a type error.
:meth:`BackendConfig.rig_values` is the one function that fills them. The device receives that one
object, never the whole rig.

:func:`device_configs` turns a rig into the configs of its devices through the registry,
:data:`BACKENDS` (each concrete config class declares its :attr:`~BackendConfig.kind`,
:attr:`~BackendConfig.name` and :attr:`~BackendConfig.device`; :func:`register` adds it, and
:mod:`joint_calib.collect.backends` registers every one in its ``configuration_*`` modules).
Every hardware table present is validated, used or not, so a mistake in it, an unknown backend
name or a table no backend reads is one :class:`~joint_calib.errors.RigError` line naming the
file and the key. The rig itself (``joint_calib.rig``) never imports this layer: ``train`` and
``calibrate`` load rigs without the hardware code.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Self, TypeVar, cast

from pydantic import Field, ValidationError

from joint_calib.errors import RigError, validation_line
from joint_calib.rig import BACKEND_NAME, DeviceSection, Rig, TableModel

SECTIONS = ("magnetic", "trackers", "robot")
"""The rig sections a hardware device serves: a backend's :attr:`BackendConfig.kind`."""

SPEED_MARGIN = 1.1
"""Default speed bound of a hardware sink relative to ``trajectory.max_speed``: generous enough
that a valid trajectory (and its interpolation round-off) never trips it, tight enough to stop a
runaway."""


def guard_max_speed(rig: Rig) -> float:
    """The speed bound of a hardware sink's :class:`~.safety.TargetGuard`, rad/s."""
    return rig.robot.max_speed or SPEED_MARGIN * rig.trajectory.max_speed


T = TypeVar("T")


@dataclass(frozen=True)
class RigField:
    """Marks a config field filled from the rest of the rig, and how to read it there."""

    get: Callable[[Rig], object]


def rig_field(get: Callable[[Rig], T]) -> T:
    """A required config field whose value is ``get(rig)``, never written in the backend's table.

    Typed as the value ``get`` returns, so ``field: X = rig_field(...)`` is checked against ``X``.
    """
    info = Field()
    info.metadata.append(RigField(get))
    return cast(T, info)


class BackendConfig(TableModel):
    """A backend's configuration: its rig table's fields and its :attr:`shared` fields."""

    kind: ClassVar[str]
    """The rig section the backend serves: ``"magnetic"``, ``"trackers"`` or ``"robot"``."""
    name: ClassVar[str]
    """Its value of ``magnetic.source`` / ``trackers.source`` / ``robot.sink`` (a
    :data:`~joint_calib.rig.BACKEND_NAME`: ``"tle493d-i2c"``)."""
    device: ClassVar[str]
    """``"module:Class"`` of its device, built from this config (``make_device``); a module
    starting with ``.`` is relative to this config's package (``".tle493d:TLE493DMagneticSource"``).
    """
    table: ClassVar[str | None] = None
    """Its own table in that section (``"i2c"`` for ``[magnetic.i2c]``), if it has one."""
    table_keys: ClassVar[str | None] = None
    """What that table holds, in a few words, for the error when it is missing (default: its
    keys)."""
    shared: ClassVar[tuple[str, ...]] = ()
    """The fields filled from the rest of the rig (its :func:`rig_field` fields), in order."""
    summary: ClassVar[str] = ""
    """What the backend talks to, in a few words (``joint-calib rig`` shows it)."""

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        cls.shared = tuple(cls.rig_getters())

    @classmethod
    def rig_getters(cls) -> dict[str, Callable[[Rig], object]]:
        """Each :func:`rig_field` field and how it reads the rig."""
        return {
            name: marker.get
            for name, info in cls.model_fields.items()
            for marker in info.metadata
            if isinstance(marker, RigField)
        }

    @classmethod
    def rig_values(cls, rig: Rig) -> dict[str, object]:
        """The values of the :func:`rig_field` fields in ``rig`` (the one place they are filled)."""
        return {name: get(rig) for name, get in cls.rig_getters().items()}

    @classmethod
    def where(cls) -> str:
        return f"{cls.kind}.{cls.table}" if cls.table else cls.kind

    @classmethod
    def own_keys(cls) -> list[str]:
        """The keys of its table (every field but the :attr:`shared` ones)."""
        return [k for k in cls.model_fields if k not in cls.shared]

    @classmethod
    def device_class(cls) -> Any:
        """The device class :attr:`device` names (its module is imported only now)."""
        module, _, attr = cls.device.partition(":")
        package = cls.__module__.rpartition(".")[0]
        return getattr(importlib.import_module(module, package or None), attr)

    @classmethod
    def from_rig(cls, rig: Rig, *, source: str | Path | None = None) -> Self:
        """Validate the backend's table of ``rig`` (one line naming the key, or the config)."""
        raw = _section(rig, cls.kind).table(cls.table) if cls.table else None
        raw = dict(raw or {})
        clash = sorted(set(raw) & set(cls.shared))
        if clash:
            raise RigError(
                f"{cls.where()}.{clash[0]}: unknown key; it belongs in [{cls.kind}] "
                "(`joint-calib rig` prints every key of the default rig)",
                path=source,
            )
        try:
            return cls.model_validate(cls.rig_values(rig) | raw)
        except ValidationError as err:
            raise RigError(_line(cls, err), path=source) from None

    def table_dict(self) -> dict[str, Any]:
        """The table as a rig file holds it, every default filled in."""
        return self.model_dump(mode="json", exclude=set(self.shared), exclude_none=True)


def _line(cls: type[BackendConfig], err: ValidationError) -> str:
    def unknown(loc: tuple[Any, ...]) -> str:
        return f"unknown key; [{cls.where()}] has {', '.join(cls.own_keys())}"

    text = validation_line(err, unknown_key=unknown)
    first = err.errors()[0]["loc"]
    if not first:  # a check across keys: its message names them
        return text
    if first[0] in cls.shared:  # validated in the rig already; only a cross-check lands here
        return f"{cls.kind}.{text}"
    return f"{cls.where()}.{text}"


@dataclass(frozen=True)
class DeviceConfigs:
    """The configs of a rig's hardware devices; ``None`` for a simulated (or absent) one."""

    magnetic: BackendConfig | None = None
    trackers: BackendConfig | None = None
    robot: BackendConfig | None = None
    tables: dict[str, BackendConfig] = field(default_factory=dict)
    """Every hardware table of the rig, validated, by its place (``"magnetic.i2c"``)."""

    def in_use(self) -> list[BackendConfig]:
        return [c for c in (self.trackers, self.magnetic, self.robot) if c is not None]


@dataclass(frozen=True)
class Backend:
    """One registry entry: which rig choice selects which config class and device class (both
    read from the config class, which declares them)."""

    config: type[BackendConfig]

    @property
    def kind(self) -> str:
        """The rig section: ``"magnetic"``, ``"trackers"`` or ``"robot"``."""
        return self.config.kind

    @property
    def name(self) -> str:
        """Its value of ``magnetic.source`` / ``trackers.source`` / ``robot.sink``."""
        return self.config.name

    @property
    def device(self) -> str:
        return self.config.device

    def config_class(self) -> type[BackendConfig]:
        return self.config

    def device_class(self) -> Any:
        return self.config.device_class()


BACKENDS: list[Backend] = []
"""The registry: every registered backend, in the order registered (:func:`register`)."""


def register(cls: type[BackendConfig]) -> Backend:
    """Add the backend whose config class is ``cls`` to :data:`BACKENDS`; its registry entry.

    ``cls`` declares :attr:`~BackendConfig.kind`, :attr:`~BackendConfig.name` (not one of the
    rig's own choices of that section) and :attr:`~BackendConfig.device`; its name, and its
    table if it has one, must be new in its section. :mod:`joint_calib.collect.backends` calls
    this for every config class of its ``configuration_*`` modules; a backend defined elsewhere
    (a test's) calls it itself and removes the entry from :data:`BACKENDS` when done.
    """
    kind, name = getattr(cls, "kind", None), getattr(cls, "name", None)
    if kind not in SECTIONS:
        raise TypeError(f"{cls.__name__}.kind: expected one of {', '.join(SECTIONS)}, got {kind!r}")
    if not isinstance(name, str) or not re.fullmatch(BACKEND_NAME, name):
        raise TypeError(f"{cls.__name__}.name: expected a name like 'tle493d-i2c', got {name!r}")
    if name in _section_class(kind).own:
        raise TypeError(f"{cls.__name__}.name: {name!r} is the rig's own {kind} choice")
    if ":" not in getattr(cls, "device", ""):
        raise TypeError(f"{cls.__name__}.device: expected 'module:Class' of its device")
    for b in BACKENDS:
        if b.kind == kind and (b.name == name or (cls.table and b.config.table == cls.table)):
            raise TypeError(f"{cls.__name__}: {kind} backend {name!r} clashes with {b.name!r}")
    entry = Backend(cls)
    BACKENDS.append(entry)
    return entry


def backend_of(config: BackendConfig) -> Backend:
    for b in BACKENDS:
        if b.config is type(config):
            return b
    raise LookupError(f"no backend is registered for {type(config).__name__}")


def _section_class(kind: str) -> type[DeviceSection]:
    return cast(type[DeviceSection], Rig.model_fields[kind].annotation)


def _section(rig: Rig, kind: str) -> DeviceSection:
    return cast(DeviceSection, getattr(rig, kind))


def _alternatives(choices: list[str]) -> str:
    quoted = [repr(c) for c in choices]
    return ", ".join(quoted[:-1]) + f" or {quoted[-1]}" if len(quoted) > 1 else quoted[0]


def _check_choices(rig: Rig, source: str | Path | None) -> None:
    """Each section names a registered backend (or the rig's own choice), has the table that
    backend needs, and holds no table that no backend of its kind reads."""
    for kind in SECTIONS:
        section = _section(rig, kind)
        mine = [b for b in BACKENDS if b.kind == kind]
        name = section.selected
        if name not in section.own and all(b.name != name for b in mine):
            choices = [*section.own, *sorted(b.name for b in mine)]
            raise RigError(
                f"{kind}.{section.selector}: unknown {section.selector} {name!r}; expected "
                f"{_alternatives(choices)}",
                path=source,
            )
        readers = sorted(b.config.table for b in mine if b.config.table)
        for table in section.tables():
            if table not in readers:
                known = ", ".join(f"[{kind}.{t}]" for t in readers) or "none"
                raise RigError(
                    f"{kind}.{table}: unknown key; no registered backend reads a [{kind}.{table}] "
                    f"table (the tables of [{kind}]: {known})",
                    path=source,
                )
        cls = next((b.config for b in mine if b.name == name), None)
        if cls is not None and cls.table is not None and section.table(cls.table) is None:
            keys = cls.table_keys or ", ".join(cls.own_keys())
            raise RigError(
                f'{kind}: {section.selector} "{name}" needs a [{cls.where()}] table ({keys})',
                path=source,
            )


def device_configs(rig: Rig, *, source: str | Path | None = None) -> DeviceConfigs:
    """Validate every hardware table of ``rig``; the configs of the devices it selects.

    ``source`` (the rig file) names the file in errors.
    """
    _check_choices(rig, source)
    chosen: dict[str, BackendConfig] = {}
    tables: dict[str, BackendConfig] = {}
    for kind in SECTIONS:
        section = _section(rig, kind)
        for backend in BACKENDS:
            if backend.kind != kind:
                continue
            cls = backend.config
            present = cls.table is not None and section.table(cls.table) is not None
            if backend.name == section.selected or present:
                config = cls.from_rig(rig, source=source)
                if present:
                    tables.setdefault(cls.where(), config)
                if backend.name == section.selected:
                    chosen[kind] = config
    return DeviceConfigs(**chosen, tables=tables)


def complete_rig(rig: Rig, configs: DeviceConfigs | None = None) -> Rig:
    """``rig`` with every hardware table's defaults filled in (what a log's metadata keeps)."""
    configs = configs or device_configs(rig)
    updates: dict[str, dict[str, Any]] = {}
    for where, config in configs.tables.items():
        kind, table = where.split(".")
        updates.setdefault(kind, {})[table] = config.table_dict()
    return rig.model_copy(
        update={k: getattr(rig, k).model_copy(update=v) for k, v in updates.items()}
    )


def check_rig(rig: Rig, *, source: str | Path | None = None) -> tuple[Rig, DeviceConfigs]:
    """Validate ``rig`` fully: the rig completed with its tables' defaults, and its configs."""
    configs = device_configs(rig, source=source)
    return complete_rig(rig, configs), configs
