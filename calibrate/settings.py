"""What the cleaning, the health flags and the readings share: the sensors' facts (from the rig)
and the rig's ``[health]`` overrides. A module of its own below all three, so none of them needs
another at call time."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from joint_calib import sensors

if TYPE_CHECKING:
    from joint_calib.collect.log_format import Log


@dataclass(frozen=True)
class HealthSettings:
    """Overrides and thresholds of the cleaning (the rig's ``[health]`` table)."""

    step_mT: float | tuple[float, ...] | None = None
    noise_mT: float | tuple[float, ...] | None = None
    spike_sigmas: float = 8.0
    spike_min_steps: float = 3.0
    frozen_false_runs: float = 0.01
    missing_constant_fraction: float = 0.99
    source: str = "defaults"

    @classmethod
    def of_rig(cls, rig: Any, source: str = "the rig's [health]") -> HealthSettings:
        h = getattr(rig, "health", None)
        if h is None:
            return cls()

        def tup(v: Any) -> Any:
            return tuple(float(x) for x in v) if isinstance(v, list | tuple) else v

        return cls(
            step_mT=tup(h.step_mT),
            noise_mT=tup(h.noise_mT),
            spike_sigmas=float(h.spike_sigmas),
            spike_min_steps=float(h.spike_min_steps),
            frozen_false_runs=float(h.frozen_false_runs),
            missing_constant_fraction=float(h.missing_constant_fraction),
            source=source,
        )

    @classmethod
    def of_rig_file(cls, rig_path: Path | None) -> HealthSettings | None:
        """The thresholds of ``--rig FILE`` (its ``[health]`` table), or None (each log's)."""
        if rig_path is None:
            return None
        from joint_calib.rig import load_rig

        return cls.of_rig(load_rig(rig_path), f"--rig {rig_path} [health]")

    @classmethod
    def of_log(cls, log: Log) -> HealthSettings:
        try:
            rig = log.rig
        except Exception:  # noqa: BLE001 - a foreign log may have no (valid) rig: the defaults
            return cls()
        return cls.of_rig(rig, "the log's rig [health]")

    def per_sensor(self, key: str, sensor_count: int) -> np.ndarray | None:
        v = getattr(self, key)
        if v is None:
            return None
        a = np.asarray(v, np.float64).reshape(-1)
        return np.broadcast_to(a if len(a) > 1 else a[:1], (sensor_count,)).astype(np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "step_mT": self.step_mT,
            "noise_mT": self.noise_mT,
            "spike_sigmas": self.spike_sigmas,
            "spike_min_steps": self.spike_min_steps,
            "frozen_false_runs": self.frozen_false_runs,
            "missing_constant_fraction": self.missing_constant_fraction,
        }


@dataclass
class SensorFacts:
    """What the log says about its sensors (from its rig), or the TLE493D-W2B6 defaults."""

    lsb_mT: float = sensors.DEFAULT_LSB_MT
    range_mT: float = sensors.DEFAULT_RANGE_MT
    mode: sensors.ReadoutMode = "12bit"
    rate_hz: float | None = None
    source: str = "defaults (TLE493D-W2B6, 12-bit): the log carries no rig"

    @classmethod
    def of_log(cls, log: Log) -> SensorFacts:
        try:
            rig = log.rig
        except Exception:  # noqa: BLE001 - a foreign log may have no (valid) rig
            return cls()
        return cls.of_rig(rig)

    @classmethod
    def of_rig(cls, rig: Any) -> SensorFacts:
        m = rig.magnetic
        mode = getattr(m, "readout_mode", None) or getattr(m, "mode", None) or "12bit"
        return cls(
            lsb_mT=float(m.lsb_mT),
            range_mT=float(m.range_mT),
            mode="8bit" if str(mode).startswith("8") else "12bit",
            rate_hz=float(m.rate_hz),
            source="the log's rig",
        )
