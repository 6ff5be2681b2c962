"""Simulated devices: the Hall sensors, the two trackers and the robot sink.

They implement the device layer's interfaces (:mod:`joint_calib.collect.devices`) over one shared
:class:`~joint_calib.collect.sim.world.SimWorld`. ``read()`` waits on the clock until the end of
the next ``block_s`` window and returns every sample *received* in it (by ``log_time``), so with
a :class:`~joint_calib.collect.devices.WallClock` a source paces itself to real time and with a
:class:`~joint_calib.collect.devices.SimClock` it returns at once. Samples are indexed from the
session start and every random draw is addressed by sample index
(:mod:`joint_calib.collect.sim.noise`), so the data do not depend on the block length.
``read(windows=n)`` returns the next ``n`` windows in one vectorised pass, the very samples ``n``
calls of ``read()`` return (``--speed max`` uses it: the per-call cost is paid once per ``n``);
the few look-backs that start from a window's first sample (the hold of a frozen sensor, the
decay of a tracker's jump after a loss) are still taken window by window.

What a driver could see is flagged in the readings' ``status``; what was *done* is in the truth
(``batch.truth``): a spike is invisible to a driver and so never flagged; a frozen sensor is
flagged ``SENSOR_FROZEN`` only where its frame counter did not advance since the previous
delivered reading; the -2048 LSB (-266.24 mT) error value is recognisable and flagged
``SENSOR_ERROR_VALUE``; a dropped reading is simply absent (its truth row says ``INJECT_DROPPED``).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.rotations import canonical_quat, compose_quat, euler_to_rotation
from joint_calib.sensors import code_limit, error_code, quantise
from joint_calib.sensors import variant as hall_variant

from ..devices import Clock, DeviceStatus, MagneticSource, RobotSink, TrackerSource
from ..log_format import (
    INJECT_DEAD,
    INJECT_DROPPED,
    INJECT_ERROR_VALUE,
    INJECT_FROZEN,
    INJECT_SPIKE,
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_SATURATED,
    TRACKER_INJECT_DROPOUT,
    TRACKER_INJECT_JUMP,
    TRACKING_CALIBRATING_OUT_OF_RANGE,
    TRACKING_RUNNING_OK,
    TRACKING_RUNNING_OUT_OF_RANGE,
    MagneticBatch,
    SimTrackerTruthBatch,
    SimTruthBatch,
    TargetBatch,
    TrackerBatch,
)
from .batches import concat_batches
from .delivery import BusRosDelivery
from .noise import IndexedDraws, PoissonEvents, SmoothSignal, rng_for
from .world import SimWorld

STREAM_MAGNETIC = 0x200
STREAM_MAGNETIC_SETUP = 0x201
STREAM_TRACKER = 0x300
STREAM_TRACKER_DROPOUT = 0x310  # + tracker index

TEMP_LSB_K = 0.24  # TLE493D-W2B6 temperature: 0.24 K/LSB (Infineon TLE493D-W2B6 data sheet)
TEMPERATURE_PERIOD_S = 300.0  # the temperature wanders over minutes
JUMP_FLAG_MIN_DEG = 0.01  # truth flags a jump while its residual offset is above the noise


def _window_bounds(start_ns: int, k: int, block_ns: int, windows: int = 1) -> tuple[int, int]:
    w0 = start_ns + k * block_ns
    return w0, w0 + windows * block_ns


def _by_window(t_ns: np.ndarray, w0: int, window_ns: int | None) -> list[slice]:
    """Slices of the sorted times ``t_ns`` (in ``[w0, …)``) that fall in consecutive windows of
    ``window_ns`` from ``w0``: the samples one ``read()`` each would have returned."""
    if window_ns is None or len(t_ns) == 0:
        return [slice(0, len(t_ns))]
    last = int((int(t_ns[-1]) - w0) // window_ns)
    edges = np.searchsorted(t_ns, w0 + window_ns * np.arange(1, last + 1), side="left")
    bounds = [0, *edges.tolist(), len(t_ns)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _lone_sample(windows: list[slice]) -> bool:
    """Does one of several windows hold a single sample? scipy turns a lone vector differently
    from one in a batch (in the last bit), so such windows are computed one by one."""
    return len(windows) > 1 and min(w.stop - w.start for w in windows) < 2


def _each_window(compute: Any, windows: list[slice], *arrays: np.ndarray) -> Any:
    """``compute(*rows, windows=[all rows])`` for each window's rows, concatenated along time."""
    return concat_batches(
        [compute(*(a[w] for a in arrays), windows=[slice(0, w.stop - w.start)]) for w in windows]
    )


class SimMagneticSource(MagneticSource):
    """All Hall sensors of the joint (the rig's part and readout mode behind the robot's firmware).

    Conversions ``n`` happen at ``magnetic.rate_hz``; ``[sim.delivery]`` decides which reach the
    host and when (:mod:`.delivery`): all of them, in order (``direct``), or the newest one at
    each publish, late, in bursts and repeated (``bus-ros``, no frame counter or temperature in
    the message, so the status holds only what the values show).
    """

    def __init__(self, world: SimWorld, clock: Clock, block_s: float):
        super().__init__()
        rig = world.rig
        self.world, self.clock = world, clock
        self.block_ns = max(1, int(round(block_s * 1e9)))
        self.rate_hz = float(rig.magnetic.rate_hz)
        self.sensor_ids = list(rig.magnetic.sensor_ids)
        self.period_ns = 1e9 / self.rate_hz
        self.lsb = float(rig.magnetic.lsb_mT)
        self.part = hall_variant(rig.magnetic.sensor)
        self.mode = rig.magnetic.readout_mode
        self.max_lsb = int(
            min(np.floor(rig.magnetic.range_mT / self.lsb + 1e-9), code_limit(self.mode))
        )
        self.error_code = error_code(self.mode)
        cfg = world.sim.magnetic
        self.noise_mT = float(cfg.noise_mT)
        f = cfg.faults
        self.faults = f
        self.p_spike = min(f.spike_rate_hz / self.rate_hz, 1.0)
        self.p_frozen = min(f.frozen_rate_hz / self.rate_hz, 1.0)
        self.p_error = min(f.error_value_rate_hz / self.rate_hz, 1.0)
        self.p_drop = float(f.drop_probability)
        self.frozen_max_samples = (
            int(np.ceil(f.frozen_duration_s.max * self.rate_hz)) if self.p_frozen > 0 else 0
        )
        self.error_max_samples = (
            int(np.ceil(f.error_value_duration_s.max * self.rate_hz)) if self.p_error > 0 else 0
        )
        s = len(self.sensor_ids)
        self.sensor_count = s
        self.dead = np.zeros(s, dtype=bool)
        self.dead[list(f.dead_sensors)] = True
        dc = world.sim.delivery
        self.via_bus = dc.kind == "bus-ros"
        self._bus: BusRosDelivery | None = None  # made at the first read (needs the start time)
        seed = world.seed
        self._draws = IndexedDraws(seed, STREAM_MAGNETIC, self._draw)
        setup = rng_for(seed, STREAM_MAGNETIC_SETUP)
        self.counter_start = setup.integers(0, 1 << 16, s).astype(np.int64)
        self.temperature_offset_c = setup.normal(0.0, 0.3, s)
        self.temperature = SmoothSignal.draw(
            setup, 1, cfg.temperature_drift_C, TEMPERATURE_PERIOD_S
        )
        self.temperature_c = float(cfg.temperature_C)
        world.register_truth(
            "magnetic",
            {
                "frame_counter_start": self.counter_start.tolist(),
                "temperature_offset_c": self.temperature_offset_c.tolist(),
                "temperature_drift": self.temperature.to_dict(),
                "saturation_lsb": self.max_lsb,
                "sensor": self.part.name,
                "readout_mode": self.mode,
                "error_code": self.error_code,
                "dead_sensors": [int(k) for k in np.flatnonzero(self.dead)],
                "delivery": dc.model_dump(mode="json"),
            },
        )
        self._window = 0
        self._prev_counter: np.ndarray | None = None  # last delivered frame counter per sensor
        self._prev_flag = np.zeros(s, dtype=np.uint32)
        self._events: list[tuple[int, str, str]] = []
        self._events_lock = threading.Lock()  # read() and drain_events() run on different threads
        self._delivered = 0
        self._flagged = 0

    # -- random draws per reading (independent of the fault settings, so noise stays the same)
    def _draw(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        s = self.sensor_count
        return {
            "noise": rng.standard_normal((n, s, 3)),
            "jitter": rng.exponential(1.0, n),
            "spike_u": rng.random((n, s)),
            "spike_dir": rng.standard_normal((n, s, 3)),
            "spike_scale": rng.uniform(0.5, 1.5, (n, s)),
            "frozen_u": rng.random((n, s)),
            "frozen_len": rng.random((n, s)),
            "error_u": rng.random((n, s)),
            "drop_u": rng.random(n),
            "error_len": rng.random((n, s)),  # appended last: earlier draws stay the same
        }

    # -- sample clock
    def sample_time_ns(self, n: np.ndarray) -> np.ndarray:
        """Physical instant of reading ``n`` (host clock)."""
        start = self.world.ensure_started()
        return (
            start
            + self.world.magnetic_phase_ns
            + np.round(np.asarray(n) * self.period_ns).astype(np.int64)
        )

    def _log_time_ns(self, n: np.ndarray, jitter: np.ndarray, t_phys: np.ndarray) -> np.ndarray:
        # jitter >= 0 (nothing arrives before it is sent) and < 0.9 period,
        # so log times stay monotonic
        jit = np.minimum(
            jitter * self.world.sim.clock.magnetic_jitter_s * 1e9, 0.9 * self.period_ns - 1e3
        )
        return t_phys + self.world.magnetic_transport_delay_ns + np.maximum(jit, 0).astype(np.int64)

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "sim",
            "device": f"simulated {self.part.name} ({self.mode}) x{self.sensor_count}",
            "delivery": self.world.sim.delivery.kind,
            "sensor_ids": self.sensor_ids,
            "rate_hz": self.rate_hz,
            "lsb_mT": self.lsb,
        }

    def status(self) -> DeviceStatus:
        state = "degraded" if np.any(self._prev_flag) else "ok"
        return DeviceStatus(
            self.name, state, f"{self._delivered} readings, {self._flagged} flagged"
        )

    def drain_events(self) -> list[tuple[int, str, str]]:
        with self._events_lock:
            out, self._events = self._events, []
        return out

    def read(self, windows: int = 1) -> MagneticBatch:
        """The readings received in the next ``windows`` windows of ``block_s`` (waits until the
        last one ends); the same as that many one-window reads."""
        start = self.world.ensure_started()
        w0, w1 = _window_bounds(start, self._window, self.block_ns, windows)
        self.clock.sleep_until(w1)
        self._window += windows
        return self.readings_between(w0, w1, window_ns=self.block_ns)

    def readings_between(self, w0: int, w1: int, window_ns: int | None = None) -> MagneticBatch:
        """Every reading received in ``[w0, w1)`` (host ns), in order. Call with
        consecutive windows. With ``window_ns``: what consecutive calls for windows of that
        length from ``w0`` return."""
        start = self.world.ensure_started()
        if self.via_bus:
            if self._bus is None:
                self._bus = BusRosDelivery(
                    self.world.sim.delivery,
                    self.world.seed,
                    start,
                    start + self.world.magnetic_phase_ns,
                    self.period_ns,
                )
            n, log_t = self._bus.between(w0, w1)
            t_phys = self.sample_time_ns(n)
        else:
            n, t_phys, log_t = self._received(w0, w1)
        windows = _by_window(log_t, w0, window_ns)
        if _lone_sample(windows):
            return _each_window(self._readings, windows, n, t_phys, log_t)
        return self._readings(n, t_phys, log_t, windows)

    def _received(self, w0: int, w1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Conversions delivered directly: index, physical time, host receive time in
        ``[w0, w1)``."""
        start = self.world.ensure_started()
        base = start + self.world.magnetic_phase_ns + self.world.magnetic_transport_delay_ns
        n_lo = max(0, int(np.floor((w0 - base - self.period_ns) / self.period_ns)) - 1)
        n_hi = max(0, int(np.ceil((w1 - base) / self.period_ns)) + 1)
        n = np.arange(n_lo, n_hi, dtype=np.int64)
        d = self._draws.range(n_lo, n_hi, ("jitter",))
        t_phys = self.sample_time_ns(n)
        log_t = self._log_time_ns(n, d["jitter"], t_phys)
        sel = (log_t >= w0) & (log_t < w1)
        return n[sel], t_phys[sel], log_t[sel]

    def _clean(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Readings as the sensor converts them, before freezing / error values / drops."""
        d = self._draws.take(idx, ("noise", "spike_u", "spike_dir", "spike_scale"))
        t = self.sample_time_ns(idx)
        q = self.world.joint_angles(t)
        rot = euler_to_rotation(q, self.world.euler)  # once for the field and the truth
        b_true = self.world.field_mT(rot)
        noisy = b_true + self.noise_mT * d["noise"]
        spike = d["spike_u"] < self.p_spike
        if spike.any():
            dirs = d["spike_dir"] / np.linalg.norm(d["spike_dir"], axis=-1, keepdims=True)
            noisy += (spike * d["spike_scale"] * self.faults.spike_size_mT)[..., None] * dirs
        raw = np.clip(quantise(noisy, self.lsb, self.mode), -self.max_lsb, self.max_lsb).astype(
            np.int32
        )
        temp_true = (
            self.temperature_c
            + self.temperature_offset_c[None, :]
            + self.temperature((t - self.world.start_ns) * 1e-9)
        )
        temp_rep = 25.0 + np.round((temp_true - 25.0) / TEMP_LSB_K) * TEMP_LSB_K
        return {
            "q": q,
            "quat": canonical_quat(rot.as_quat()),
            "b_true": b_true,
            "raw": raw,
            "spike": spike,
            "temp_true": temp_true,
            "temp_rep": temp_rep,
        }

    def _runs(
        self, idx: np.ndarray, p: float, duration: Any, max_samples: int, u: str, length: str
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Fault runs over conversions: a run starts at conversion ``k`` (per sensor) where draw
        ``u`` is below ``p`` and lasts ``duration`` (a range, s; at least one conversion).

        Returns ``(inside, last_outside, e0)``: for every conversion ``e0 … idx[-1]``, whether
        it lies in a run, and the latest conversion before it that does not (``-1``: none since
        ``e0``); the look-back ``e0`` reaches past any run that covers ``idx[0]``.
        """
        s = self.sensor_count
        look = 2 * max_samples + 1
        e0 = max(0, int(idx[0]) - look)
        e1 = int(idx[-1]) + 1
        d = self._draws.range(e0, e1, (u, length))
        m = e1 - e0
        starts = d[u] < p
        lengths = np.maximum(
            np.round((duration.min + (duration.max - duration.min) * d[length]) * self.rate_hz), 1
        ).astype(np.int64)
        si, ss = np.nonzero(starts)
        diff = np.zeros((m + 1, s), dtype=np.int64)
        np.add.at(diff, (si, ss), 1)
        np.add.at(diff, (np.minimum(si + lengths[si, ss], m), ss), -1)
        inside = np.cumsum(diff[:-1], axis=0) > 0
        local = np.arange(m)[:, None]
        last_outside = np.maximum.accumulate(np.where(inside, -1, local), axis=0)
        return inside, last_outside, e0

    def _frozen(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per reading and sensor: frozen? and the index of the reading it repeats."""
        s = self.sensor_count
        held = np.repeat(idx[:, None], s, axis=1)
        if self.frozen_max_samples == 0 or len(idx) == 0:
            return np.zeros((len(idx), s), dtype=bool), held
        frozen, last_good, e0 = self._runs(
            idx,
            self.p_frozen,
            self.faults.frozen_duration_s,
            self.frozen_max_samples,
            "frozen_u",
            "frozen_len",
        )
        if e0 > 0:
            # a chain of runs longer than the look-back: hold the reading just before it
            held_ext = np.where(last_good < 0, e0 - 1, e0 + last_good)
        else:
            frozen &= last_good >= 0  # the very first readings have nothing to repeat
            held_ext = e0 + np.maximum(last_good, 0)
        pos = idx - e0
        fz = frozen[pos]
        return fz, np.where(fz, held_ext[pos], held)

    def _error_runs(self, idx: np.ndarray) -> np.ndarray:
        """Per reading and sensor: inside a run of the error value?"""
        if self.p_error <= 0 or len(idx) == 0:
            return np.zeros((len(idx), self.sensor_count), dtype=bool)
        inside, _, e0 = self._runs(
            idx,
            self.p_error,
            self.faults.error_value_duration_s,
            self.error_max_samples,
            "error_u",
            "error_len",
        )
        return inside[idx - e0]

    def _readings(
        self, idx: np.ndarray, t_phys: np.ndarray, log_t: np.ndarray, windows: list[slice]
    ) -> MagneticBatch:
        s = self.sensor_count
        world = self.world
        pub = t_phys + world.magnetic_clock_offset_ns
        if self.frozen_max_samples == 0 or len(windows) < 2:
            frozen, held = self._frozen(idx)
        else:  # the hold looks back from each window's first reading
            parts = [self._frozen(idx[w]) for w in windows]
            frozen = np.concatenate([p[0] for p in parts])
            held = np.concatenate([p[1] for p in parts])
        need = np.unique(np.concatenate([idx, held[frozen]])) if frozen.any() else idx
        clean = self._clean(need)
        at = np.searchsorted(need, idx)
        raw = clean["raw"][at].copy()
        temp_rep = clean["temp_rep"][at].copy()
        counter = self.counter_start[None, :] + idx[:, None]
        if frozen.any():
            h_at = np.searchsorted(need, held)
            fr, fs = np.nonzero(frozen)
            raw[fr, fs] = clean["raw"][h_at[fr, fs], fs]
            temp_rep[fr, fs] = clean["temp_rep"][h_at[fr, fs], fs]
            counter[fr, fs] = self.counter_start[fs] + held[fr, fs]
        d = self._draws.take(idx, ("drop_u",))
        error = self._error_runs(idx) & ~frozen
        raw[error] = self.error_code
        dead = np.broadcast_to(self.dead[None, :], raw.shape[:2])
        raw[dead] = 0  # a dead sensor's bytes are all zero: the field, the frame counter too
        counter[dead] = 0
        dropped = d["drop_u"] < self.p_drop

        injected = np.zeros((len(idx), s), dtype=np.uint32)
        injected[clean["spike"][at] & ~frozen & ~error & ~dead] |= INJECT_SPIKE
        injected[frozen & ~dead] |= INJECT_FROZEN
        injected[error & ~dead] |= INJECT_ERROR_VALUE
        injected[dead] |= INJECT_DEAD
        injected[dropped] |= INJECT_DROPPED

        truth = SimTruthBatch(
            log_time_ns=log_t,
            publish_time_ns=pub,
            true_time_ns=t_phys,
            q=clean["q"][at],
            quat=clean["quat"][at],
            injected=injected,
            field_true_mT=clean["b_true"][at].astype(np.float32),
            temperature_c=clean["temp_true"][at].astype(np.float32),
        )

        keep = ~dropped
        raw, counter, temp_rep = raw[keep], counter[keep], temp_rep[keep]
        err_k = error[keep] & ~dead[keep]
        status = np.zeros(raw.shape[:2], dtype=np.uint32)
        status[err_k] |= SENSOR_ERROR_VALUE
        status[(np.abs(raw) >= self.max_lsb).any(axis=-1) & ~err_k] |= SENSOR_SATURATED
        # what a driver can see of a frozen sensor: its frame counter did not advance (a message
        # through ROS carries no counter, so there it sees nothing)
        if len(counter) and not self.via_bus:
            prev = np.concatenate(
                [
                    self._prev_counter[None] if self._prev_counter is not None else counter[:1] - 1,
                    counter[:-1],
                ]
            )
            status[counter == prev] |= SENSOR_FROZEN
            self._prev_counter = counter[-1].copy()
        if len(counter):
            self._note_events(log_t[keep], status, counter)
            self._prev_flag = status[-1].copy()
        self._delivered += len(raw)
        self._flagged += int(np.any(status != 0, axis=1).sum())
        return MagneticBatch(
            log_time_ns=log_t[keep],
            publish_time_ns=pub[keep],
            field_mT=(raw * self.lsb).astype(np.float32),
            status=status,
            temperature_c=None if self.via_bus else temp_rep.astype(np.float32),
            frame_counter=None if self.via_bus else (counter % (1 << 32)).astype(np.uint32),
            truth=truth,
        )

    def _note_events(self, log_t: np.ndarray, status: np.ndarray, counter: np.ndarray) -> None:
        prev = np.concatenate([self._prev_flag[None], status[:-1]])
        for bit, text in (
            (SENSOR_FROZEN, "frame counter stuck (frozen readings)"),
            (SENSOR_ERROR_VALUE, f"error value {self.error_code} LSB on every axis"),
        ):
            onset = (status & bit).astype(bool) & ~(prev & bit).astype(bool)
            with self._events_lock:
                for i, k in zip(*np.nonzero(onset), strict=True):
                    self._events.append(
                        (int(log_t[i]), "WARNING", f"sensor {self.sensor_ids[k]}: {text}")
                    )


class SimTrackerSource(TrackerSource):
    """The base and moving Vive trackers, polled together as OpenVR's
    ``GetDeviceToAbsoluteTrackingPose`` does (index 0 = base, 1 = moving)."""

    def __init__(self, world: SimWorld, clock: Clock, block_s: float):
        super().__init__()
        rig = world.rig
        self.world, self.clock = world, clock
        self.block_ns = max(1, int(round(block_s * 1e9)))
        self.rate_hz = float(rig.trackers.rate_hz)
        self.period_ns = 1e9 / self.rate_hz
        self.serials = (rig.trackers.base_serial, rig.trackers.moving_serial)
        cfg = world.sim.trackers
        self.cfg = cfg
        self.jitter_ns = world.sim.clock.tracker_jitter_s * 1e9
        seed = world.seed
        self._draws = IndexedDraws(seed, STREAM_TRACKER, self._draw)
        dd = cfg.dropout_duration_s

        def marks(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
            axis = rng.standard_normal((n, 3))
            return {
                "duration_s": rng.uniform(dd.min, dd.max, n),
                "calibrating": rng.random(n) < 0.3,
                "axis": axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12),
            }

        self._dropouts = [
            PoissonEvents(seed, STREAM_TRACKER_DROPOUT + j, cfg.dropout_rate_hz, marks)
            for j in range(2)
        ]
        self._window = 0
        self._last_pos: np.ndarray | None = (
            None  # last reported pose per tracker (frozen in a loss)
        )
        self._last_quat: np.ndarray | None = None
        self._last_valid = np.ones(2, dtype=bool)
        self._events: list[tuple[int, str, str]] = []
        self._events_lock = threading.Lock()  # read() and drain_events() run on different threads
        self._polls = 0

    def _draw(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        return {
            "jitter": np.abs(rng.standard_normal(n)),
            "rot": rng.standard_normal((n, 2, 3)),
            "pos": rng.standard_normal((n, 2, 3)),
        }

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "sim",
            "device": "simulated HTC Vive Tracker x2",
            "serials": list(self.serials),
            "roles": ["base", "moving"],
            "rate_hz": self.rate_hz,
        }

    def status(self) -> DeviceStatus:
        lost = [r for r, v in zip(("base", "moving"), self._last_valid, strict=True) if not v]
        return DeviceStatus(
            self.name,
            "lost" if lost else "ok",
            ("lost: " + ", ".join(lost)) if lost else f"{self._polls} polls",
        )

    def drain_events(self) -> list[tuple[int, str, str]]:
        with self._events_lock:
            out, self._events = self._events, []
        return out

    def poll_time_ns(self, m: np.ndarray, jitter: np.ndarray) -> np.ndarray:
        start = self.world.ensure_started()
        jit = np.minimum(jitter * self.jitter_ns, 0.4 * self.period_ns).astype(np.int64)
        return start + np.round(np.asarray(m) * self.period_ns).astype(np.int64) + jit

    def read(self, windows: int = 1) -> TrackerBatch:
        """The polls in the next ``windows`` windows of ``block_s`` (waits until the last one
        ends); the same as that many one-window reads."""
        start = self.world.ensure_started()
        w0, w1 = _window_bounds(start, self._window, self.block_ns, windows)
        self.clock.sleep_until(w1)
        self._window += windows
        return self.polls_between(w0, w1, window_ns=self.block_ns)

    def polls_between(self, w0: int, w1: int, window_ns: int | None = None) -> TrackerBatch:
        """Every poll in ``[w0, w1)`` (host ns). Call with consecutive windows. With
        ``window_ns``: what consecutive calls for windows of that length from ``w0`` return."""
        start = self.world.ensure_started()
        m_lo = max(0, int(np.floor((w0 - start) / self.period_ns)) - 1)
        m_hi = max(0, int(np.ceil((w1 - start) / self.period_ns)) + 1)
        m = np.arange(m_lo, m_hi, dtype=np.int64)
        d = self._draws.range(m_lo, m_hi)
        poll = self.poll_time_ns(m, d["jitter"])
        sel = (poll >= w0) & (poll < w1)
        poll = poll[sel]
        d = {k: v[sel] for k, v in d.items()}
        windows = _by_window(poll, w0, window_ns)
        if _lone_sample(windows):
            keys = list(d)
            return _each_window(
                lambda p, *v, windows: self._polls_at(p, dict(zip(keys, v, strict=True)), windows),
                windows,
                poll,
                *(d[k] for k in keys),
            )
        return self._polls_at(poll, d, windows)

    def _loss(self, j: int, t_rel: np.ndarray) -> dict[str, np.ndarray]:
        """Dropout state of tracker ``j`` at poll times ``t_rel`` (s since start)."""
        cfg = self.cfg
        n = len(t_rel)
        out = {
            "lost": np.zeros(n, bool),
            "result": np.full(n, TRACKING_RUNNING_OK, np.int32),
            "jump": np.zeros((n, 3)),
            "jumping": np.zeros(n, bool),
        }
        if cfg.dropout_rate_hz <= 0 or n == 0:
            return out
        back = cfg.dropout_duration_s.max + (10 * cfg.jump_decay_s if cfg.jump_deg > 0 else 0.0)
        ev = self._dropouts[j].between(float(t_rel[0]) - back, float(t_rel[-1]) + 1e-9)
        if len(ev["start_s"]) == 0:
            return out
        t = t_rel[:, None]
        st, en = ev["start_s"][None, :], (ev["start_s"] + ev["duration_s"])[None, :]
        inside = (t >= st) & (t < en)
        out["lost"] = inside.any(axis=1)
        first = np.argmax(inside, axis=1)
        code = np.where(
            ev["calibrating"], TRACKING_CALIBRATING_OUT_OF_RANGE, TRACKING_RUNNING_OUT_OF_RANGE
        )
        out["result"] = np.where(out["lost"], code[first], TRACKING_RUNNING_OK).astype(np.int32)
        if cfg.jump_deg > 0:
            since = t - en
            after = since >= 0
            w = np.where(after, np.exp(-np.maximum(since, 0) / cfg.jump_decay_s), 0.0)
            out["jump"] = np.radians(cfg.jump_deg) * (w @ ev["axis"])
            # flagged while the residual offset exceeds the orientation noise (>= 0.01°)
            residual = np.degrees(np.linalg.norm(out["jump"], axis=1))
            out["jumping"] = (residual > max(cfg.orientation_noise_deg, JUMP_FLAG_MIN_DEG)) & ~out[
                "lost"
            ]
        return out

    def _polls_at(
        self, poll: np.ndarray, d: dict[str, np.ndarray], windows: list[slice]
    ) -> TrackerBatch:
        world, cfg = self.world, self.cfg
        n = len(poll)
        true_t = poll - world.tracker_latency_ns
        if n == 0:
            z = np.zeros(0, np.int64)
            return TrackerBatch(
                z,
                z,
                np.zeros((0, 2, 3)),
                np.zeros((0, 2, 4)),
                np.zeros((0, 2), bool),
                np.zeros((0, 2), bool),
                np.zeros((0, 2), np.int32),
                truth=SimTrackerTruthBatch(
                    z, z, z, np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 2), np.uint32)
                ),
            )
        poses = world.tracker_poses(true_t)
        t_rel = (poll - world.start_ns) * 1e-9
        pos = poses["position_m"] + cfg.position_noise_m * d["pos"]
        quat = np.empty((n, 2, 4))
        valid = np.ones((n, 2), bool)
        result = np.full((n, 2), TRACKING_RUNNING_OK, np.int32)
        injected = np.zeros((n, 2), np.uint32)
        sigma = np.radians(cfg.orientation_noise_deg)
        for j, rot in enumerate((poses["base"], poses["moving"])):
            if self.cfg.dropout_rate_hz <= 0 or len(windows) < 2:
                loss = self._loss(j, t_rel)
            else:  # the decay after a loss looks back from each window's first poll
                parts = [self._loss(j, t_rel[w]) for w in windows]
                loss = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            noisy = compose_quat(
                compose_quat(
                    Rotation.from_rotvec(loss["jump"]).as_quat(),
                    Rotation.from_rotvec(sigma * d["rot"][:, j]).as_quat(),
                ),
                rot.as_quat(),
            )
            quat[:, j] = canonical_quat(noisy)
            valid[:, j] = ~loss["lost"]
            result[:, j] = loss["result"]
            injected[loss["lost"], j] |= TRACKER_INJECT_DROPOUT
            injected[loss["jumping"], j] |= TRACKER_INJECT_JUMP
        if self._last_pos is None or self._last_quat is None:
            self._last_pos, self._last_quat = pos[0].copy(), quat[0].copy()
        last_pos, last_quat = self._last_pos, self._last_quat
        # during a loss OpenVR keeps reporting the last pose it had (bPoseIsValid = false)
        for j in range(2):
            idx = np.where(valid[:, j], np.arange(n), -1)
            last = np.maximum.accumulate(idx)
            lost = ~valid[:, j]
            from_prev = lost & (last < 0)
            from_here = lost & (last >= 0)
            pos[from_here, j] = pos[last[from_here], j]
            quat[from_here, j] = quat[last[from_here], j]
            pos[from_prev, j] = last_pos[j]
            quat[from_prev, j] = last_quat[j]
            self._note_events(poll, valid[:, j], result[:, j], j)
        self._last_pos, self._last_quat = pos[-1].copy(), quat[-1].copy()
        self._last_valid = valid[-1].copy()
        self._polls += n
        truth = SimTrackerTruthBatch(
            log_time_ns=poll,
            publish_time_ns=poll.copy(),
            true_time_ns=true_t,
            q=poses["q"],
            relative_quat=canonical_quat(poses["relative"].as_quat()),
            injected=injected,
        )
        return TrackerBatch(
            log_time_ns=poll,
            publish_time_ns=poll.copy(),
            position_m=pos,
            quat=quat,
            pose_valid=valid,
            connected=np.ones((n, 2), bool),
            tracking_result=result,
            truth=truth,
        )

    def _note_events(self, poll: np.ndarray, valid: np.ndarray, result: np.ndarray, j: int) -> None:
        prev = np.concatenate([[self._last_valid[j]], valid[:-1]])
        role = ("base", "moving")[j]
        with self._events_lock:
            for i in np.nonzero(prev & ~valid)[0]:
                self._events.append(
                    (
                        int(poll[i]),
                        "WARNING",
                        f"tracker {role} ({self.serials[j]}): "
                        f"tracking lost (result {int(result[i])})",
                    )
                )
            for i in np.nonzero(~prev & valid)[0]:
                self._events.append(
                    (int(poll[i]), "INFO", f"tracker {role} ({self.serials[j]}): tracking regained")
                )


class SimRobotSink(RobotSink):
    """Passes commanded targets to the simulated robot."""

    def __init__(self, world: SimWorld):
        super().__init__()
        self.world = world

    def connect(self) -> None:
        super().connect()
        self.world.sink_connected = True

    def send(self, targets: TargetBatch) -> TargetBatch:
        self.world.sink_connected = True
        self.world.command(targets)
        return targets

    def describe(self) -> dict[str, Any]:
        rc = self.world.sim.robot
        return {
            "backend": "sim",
            "device": "simulated tendon-driven joint",
            "delay_s": rc.delay_s,
            "lag_s": rc.lag_s,
            "rate_limit": rc.rate_limit,
        }

    def drain_events(self) -> list[tuple[int, str, str]]:
        return self.world.drain_events()
