"""The joints' readings, from collect's sources to the live loop's :class:`Reading` values.

Each adapter is a :class:`~.loop.ReadingSource` for one joint: ``read()`` blocks briefly and
returns the readings that arrived. Everything a source delivers (readings with their
status bits and, for the simulator, its truth; tracker polls; commanded targets; device events)
is also handed to ``tee`` as collect's own batches, so the session log holds the inputs exactly as
``joint-calib collect`` writes them.

* ``sim``: :class:`~.sim.PacedSimRig`, the simulated joint on its random walk in real time;
  each reading carries the simulator's true orientation as its reference.
* ``tle493d-i2c``: collect's I2C driver, one poll per reading.
* ``rosbridge``: one shared subscription per rosbridge topic (:mod:`.rosbridge`),
  demultiplexed by ``joint_id`` into one source per joint.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np

from joint_calib.collect.backends.ticker import SteadyWallClock
from joint_calib.collect.devices import MagneticSource, TrackerSource
from joint_calib.collect.log_format import MagneticBatch, TargetBatch
from joint_calib.errors import RigError
from joint_calib.rig import Rig

from .loop import STEADY_BASE_NS, Reading


def live_clock() -> SteadyWallClock:
    """The devices' clock: the loop's own time base (:func:`.loop.steady_ns`), so receive times
    and the watchdog agree and a wall-clock step moves neither."""
    return SteadyWallClock(base_ns=STEADY_BASE_NS)


Tee = Callable[[Any], None]
"""Receives every batch (and ``(t_ns, level, text)`` event) a joint's devices delivered."""


def readings_of(
    batch: MagneticBatch,
    targets: tuple[list[int], np.ndarray] | None = None,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[Reading]:
    """One :class:`Reading` per row of ``batch``; ``targets`` = (receive times, angles) to hold
    the newest command before each reading; ``reference`` = (sample times, quaternions).

    (A batch is a reading or two: the times are bisected as Python ints, not searched by numpy,
    whose per-call cost would be most of this on the path to the estimate.)"""
    receive, sample = batch.log_time_ns.tolist(), batch.publish_time_ns.tolist()
    ref_t = reference[0].tolist() if reference is not None else []
    fc = batch.frame_counter
    out = []
    for i in range(len(receive)):
        target = None
        if targets is not None:
            k = bisect.bisect_right(targets[0], receive[i]) - 1
            if k >= 0:
                target = targets[1][k]
        ref = None
        if reference is not None:
            k = bisect.bisect_left(ref_t, sample[i])
            if k < len(ref_t) and ref_t[k] == sample[i]:
                ref = reference[1][k]
        out.append(
            Reading(
                receive[i],
                sample[i],
                batch.field_mT[i],
                batch.status[i],
                fc[i] if fc is not None else None,
                target,
                ref,
            )
        )
    return out


class SimReadings:
    """A simulated joint in real time (see :mod:`.sim`); ``alone``: the only joint in this
    process."""

    def __init__(
        self, rig: Rig, seed: int, tee: Tee, *, with_trackers: bool = True, alone: bool = False
    ):
        from .sim import YIELD_S, PacedSimRig

        # alone in the process: delivered on time (see YIELD_S)
        self.sim = PacedSimRig(
            rig, seed, with_trackers=with_trackers, yield_s=YIELD_S if alone else 0.0
        )
        self.tee = tee
        self.received = 0
        self._targets_t: list[int] = []
        self._targets_q = np.zeros((0, 3))

    @property
    def world(self) -> Any:
        return self.sim.world

    def describe(self) -> dict[str, Any]:
        return self.sim.describe()

    def connect(self) -> None:
        self.sim.connect()

    def disconnect(self) -> None:
        self.sim.disconnect()

    def read(self) -> Sequence[Reading]:
        due = self.sim.read(timeout_s=0.1)
        if due.targets is not None and len(due.targets):
            self.tee(due.targets)
            self._hold_targets(due.targets)
        if due.trackers is not None:
            self.tee(due.trackers)
        for event in due.events or ():
            self.tee(event)
        mag = due.magnetic
        if mag is None:
            return []
        self.tee(mag)
        if len(mag) == 0:
            return []
        truth = mag.truth
        reference = (truth.publish_time_ns, truth.quat) if truth is not None else None
        out = readings_of(mag, (self._targets_t, self._targets_q), reference)
        self.received += len(out)
        return out

    def _hold_targets(self, targets: TargetBatch) -> None:
        # the newest few suffice: readings come after the targets released with them
        self._targets_t = self._targets_t[-8:] + targets.log_time_ns.tolist()
        self._targets_q = np.concatenate([self._targets_q[-8:], targets.q])


class DeviceReadings:
    """A collect :class:`MagneticSource` (I2C driver, or one joint of a shared rosbridge
    subscription): each batch it returns becomes readings."""

    def __init__(self, source: MagneticSource, tee: Tee):
        self.source = source
        self.tee = tee
        self.received = 0

    def describe(self) -> dict[str, Any]:
        return self.source.describe()

    def connect(self) -> None:
        self.source.connect()

    def disconnect(self) -> None:
        self.source.disconnect()

    def read(self) -> Sequence[Reading]:
        return self._readings(self.source.read())

    @property
    def pending(self) -> bool:
        """Whether the device can say at once what has arrived (:meth:`read_pending`)."""
        return callable(getattr(self.source, "read_pending", None)) and hasattr(
            self.source, "on_pending"
        )

    def read_pending(self) -> Sequence[Reading]:
        """What has arrived, at once (a device with ``read_pending``: one rosbridge joint)."""
        return self._readings(self.source.read_pending())  # type: ignore[attr-defined]

    def wake_on(self, wake: Callable[[], None]) -> None:
        """Have the device call ``wake()`` whenever a reading arrives."""
        self.source.on_pending = wake  # type: ignore[attr-defined]

    def _readings(self, batch: MagneticBatch | None) -> Sequence[Reading]:
        for event in self.source.drain_events():
            self.tee(event)
        if batch is None or len(batch) == 0:
            return []
        self.tee(batch)
        out = readings_of(batch)
        self.received += len(out)
        return out


def magnetic_source(rig: Rig, shared: dict[tuple, Any], rig_path: Any = None) -> MagneticSource:
    """The hardware magnetic source of ``rig``; rosbridge joints share one subscription per
    (host, port, topic) in ``shared``."""
    from joint_calib.collect.backends.configs import device_configs
    from joint_calib.collect.backends.configuration_rosbridge import MagneticRosbridgeConfig
    from joint_calib.collect.factory import make_device

    source = rig.magnetic.source
    clock = live_clock()
    cfg = device_configs(rig, source=rig_path).magnetic
    if cfg is not None and not isinstance(cfg, MagneticRosbridgeConfig):
        return cast(MagneticSource, make_device(cfg, clock))  # the magnetic backend's device
    if isinstance(cfg, MagneticRosbridgeConfig):
        from .rosbridge import SharedMagneticSubscription

        key = (cfg.host, cfg.port, cfg.topic)
        if key not in shared:
            shared[key] = SharedMagneticSubscription(cfg, clock)
        return shared[key].source(cfg, rig.joint.name)
    raise RigError(
        f"magnetic.source = {source!r} cannot feed a live estimate; use sim or a magnetic "
        "backend (tle493d-i2c, rosbridge, ...)"
    )


class TrackerPump:
    """A rig's OpenVR trackers, read on their own thread and handed to ``tee`` (recorded)."""

    def __init__(self, rig: Rig, tee: Tee, rig_path: Any = None):
        from joint_calib.collect.backends.configs import device_configs
        from joint_calib.collect.factory import make_device

        cfg = device_configs(rig, source=rig_path).trackers
        if cfg is None:
            raise RigError(f"{rig.joint.name}: its rig has no tracker device to read")
        self.source = cast(TrackerSource, make_device(cfg, live_clock()))  # the trackers' device
        self.tee = tee
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def connect(self) -> None:
        self.source.connect()
        self._thread = threading.Thread(target=self._run, name="trackers", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                batch = self.source.read()
                if batch is not None and len(batch):
                    self.tee(batch)
                for event in self.source.drain_events():
                    self.tee(event)
        except BaseException as exc:  # noqa: BLE001 - the session reports it
            self.error = exc

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.source.disconnect()
