"""The live estimation loop: readings in one at a time, estimates out, never stale.

The loop knows models, not devices. A :class:`JointLoop` sees one joint's readings as
:class:`Reading` values and hands every estimate to a publisher and to observers (a recorder, a
viewer), all plain callables; a :class:`LiveSession` runs the joints side by side, each pulling
from its :class:`ReadingSource`, with one watchdog over all of them. :mod:`.sources` and
:mod:`.rosbridge` adapt collect's device sources and the rosbridge publisher to these interfaces,
so this module imports nothing from ``collect``.

Fail safe, never stale, never invented:

* A reading's stamp is checked against the joint's previous one: a stamp that is not a finite
  time, that lies before (or on) the previous one, or further ahead of this host's clock than
  :data:`MAX_FUTURE_S` is refused: no estimate, counted by kind, an event.
* A reading with no usable sensor gives an invalid estimate at once (``flagged``), and a model
  whose output is not finite (a NaN that the 6D map would turn into a default rotation) an
  invalid one (``fault``): never a value the sensors did not measure.
* An estimate whose reading is older than the watchdog time when it would leave is dropped, not
  published (counted): its age is the time since the reading arrived plus how much later than
  the joint's fastest delivery it arrived (a backlog on the link), plus the publisher's usual
  round trip (the way out).
* A reading's flagged sensors (the live reading check of :mod:`joint_calib.calibrate.readings`)
  go through the model's own fault handling
  (:class:`~joint_calib.train.streaming.JointEstimator`), never as raw values; an estimate
  from a partly flagged reading is ``degraded``.
* No reading for longer than the watchdog time: the joint's estimate is published as invalid
  (``stale``, no angles), at the rig's nominal rate while it lasts, with an event at the start and
  at the end. The last good value is never repeated. The watchdog counts on the monotonic clock
  (:func:`steady_ns`), so a step of the wall clock neither fires nor silences it.
* A gap longer than the dataset's episode gap starts a fresh estimator stream, exactly as
  ``predict`` and ``evaluate`` start a new stream at a gap.
"""

from __future__ import annotations

import contextlib
import gc
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np

from joint_calib.train.streaming import EstimatorGroup, JointEstimator

DEFAULT_WATCHDOG_PERIODS = 10
"""Default watchdog time in nominal reading periods of the rig (65 Hz: 154 ms)."""
MIN_WATCHDOG_S = 0.05
"""The watchdog never fires faster than this, whatever the rate (scheduling noise alone)."""
RESET_GAP_S = 0.5
"""A gap longer than this between readings starts a new estimator stream: the gap at which a
dataset starts a new episode (``joint-calib align --episode-gap-s``'s default) and ``predict``
a new stream, so the live estimates match theirs."""
STARTUP_GRACE_S = 2.0
"""Before a joint's first reading its estimates are invalid (there is none yet), but a warning
waits this long: connecting a source takes a moment."""
WATCHDOG_TICK_S = 0.005
READ_WAIT_S = 0.1
"""The estimating thread of joints estimated together looks at its stop flag this often (and at
their watchdogs every :data:`WATCHDOG_TICK_S`)."""
STATUS_WINDOW_S = 2.0

MAX_FUTURE_S = 1.0
"""A reading stamped further ahead of this host's clock than this is refused (the robot's clock
is expected in sync with the host's to well within it: NTP or chrony on both)."""
OFFSET_WINDOW_S = 10.0
"""The joint's fastest delivery (receive time minus stamp) is the minimum over this long: a
backlog on the link (a stalled robot-side bridge) shows as readings arriving later than that."""
MAX_REFUSAL_EVENTS = 10
"""Refused readings are reported one by one up to this many per kind, then every 1000th."""

VALID_STATUSES = ("ok", "degraded")
INVALID_STATUSES = ("stale", "flagged", "fault")

STEADY_BASE_NS = time.time_ns() - time.monotonic_ns()
IDLE_SHARE = 0.125
"""The shared estimating thread counts as idle once no reading has come for this share of the
shortest period (65 Hz: 1.9 ms): the joints' readings of one instant come within it."""
IDLE_COLLECTION_FACTOR = 4
"""While a session's threads run with ``between_readings``, the interpreter's own collections
start only at this many times their usual count of new objects, so that an idle estimating
thread collects first (:func:`collect_if_due`, in the session's ``between_readings``). One
simulated joint's collections (51 in 15 s, 0.2–0.3 ms each, in whichever thread allocated)
overlapped 11–32 % of its slowest 2 % of readings, 0–1 % of the rest. Not more: a collection
the interpreter does make then takes that many times as long (20×: 5–10 ms each on five joints'
rosbridge traffic, before the estimating thread first idled)."""


@contextlib.contextmanager
def collections_between_readings() -> Iterator[None]:
    """While entered, the interpreter collects where :func:`collect_if_due` says (its own
    trigger kept, further off, for a thread that allocates without estimating)."""
    old = gc.get_threshold()
    gc.set_threshold(old[0] * IDLE_COLLECTION_FACTOR, old[1], old[2])
    try:
        yield
    finally:
        gc.set_threshold(*old)


def collect_if_due(threshold: tuple[int, int, int] = (700, 10, 10)) -> None:
    """The collection the interpreter would have made by now at its usual ``threshold``
    (Python's defaults): of the oldest generation whose count is past it. Called between
    readings (by an idle estimating thread), so that no reading waits for one."""
    counts = gc.get_count()
    if counts[0] < threshold[0]:
        return
    gen = 2 if counts[2] >= threshold[2] else 1 if counts[1] >= threshold[1] else 0
    gc.collect(gen)


def steady_ns() -> int:
    """This process's host clock for durations: ns since the epoch at the start, then monotonic
    (a wall-clock step moves neither watchdogs nor latencies)."""
    return STEADY_BASE_NS + time.monotonic_ns()


class ReadingCheck(Protocol):
    """The causal fault check of one joint's readings (``calibrate.readings.LiveReadingCheck``)."""

    flags: np.ndarray

    def update(
        self,
        field_mT: np.ndarray,
        status: np.ndarray | None = None,
        frame_counter: np.ndarray | None = None,
    ) -> np.ndarray: ...

    def reset(self) -> None: ...


@dataclass(slots=True)
class Reading:
    """One reading of every sensor of a joint, as a source delivered it."""

    receive_ns: int  # host clock (ns since the epoch) when this process got it
    sample_ns: int  # the source's own sample time (the message's stamp)
    field_mT: np.ndarray  # (S, 3), NaN where missing
    status: np.ndarray | None = None  # (S,) the driver's status bits (read by the check)
    frame_counter: np.ndarray | None = None  # (S,)
    target: np.ndarray | None = None  # (3,) commanded angles (rad) when known (DVBF input)
    reference_quat: np.ndarray | None = None  # (4,) the true orientation when known (simulator)


class ReadingSource(Protocol):
    """Where one joint's readings come from. ``read`` blocks for at most about 0.1 s and returns
    the readings that arrived (possibly none), oldest first."""

    def read(self) -> Sequence[Reading]: ...


class PendingSource(ReadingSource, Protocol):
    """A source that can also be estimated with others on one thread (:class:`LiveSession`):
    where ``pending`` is true, ``read_pending`` returns at once what has arrived, and
    ``wake_on(wake)`` has it call ``wake()`` from its own thread whenever a reading arrives."""

    pending: bool

    def read_pending(self) -> Sequence[Reading]: ...

    def wake_on(self, wake: Callable[[], None]) -> None: ...


class Outbox(Protocol):
    """A publisher's way out that can hold what several estimates send and hand it on at once
    (one wake-up of the network thread for a batch instead of one per message)."""

    def hold(self) -> None: ...

    def flush(self) -> None: ...


class Wake:
    """Set from any thread (a reading arrived); waited on by the one estimating thread."""

    def __init__(self) -> None:
        self._cv = threading.Condition(threading.Lock())
        self._set = False

    def __call__(self) -> None:
        with self._cv:
            if not self._set:
                self._set = True
                self._cv.notify()

    def wait(self, timeout_s: float) -> bool:
        with self._cv:
            if not self._set:
                self._cv.wait(timeout_s)
            was, self._set = self._set, False
            return was


@dataclass(slots=True)
class _Admitted:
    """A reading let through to the model, with what its estimate needs from before."""

    reading: Reading
    late_ns: int
    gap: int | None
    ok: np.ndarray
    flags: np.ndarray


@dataclass(slots=True)
class LiveEstimate:
    """One published estimate of one joint."""

    joint: str
    seq: int
    status: str  # "ok", "degraded" (valid); "stale", "flagged", "fault" (invalid: no angles)
    sample_ns: int  # the stamp: the reading's sample time (invalid: extrapolated on its clock)
    receive_ns: int  # when its reading arrived (invalid: when it was declared)
    q: np.ndarray | None  # (3,) rad, the rig's Euler convention; None when invalid
    quat: np.ndarray | None  # (4,) x, y, z, w
    std_rad: float  # the model's own uncertainty; NaN where it has none
    sensors_used: int
    sensor_flags: np.ndarray  # (S,) the check's fault bits per sensor, 0 = usable
    error_deg: float = math.nan  # against the reading's reference orientation, when it has one
    reason: str = ""  # why it is invalid
    has_reading: bool = True  # False for the watchdog's invalid estimates
    sent_ns: int = 0  # when the publisher handed it on (set after publishing)

    @property
    def valid(self) -> bool:
        return self.status in VALID_STATUSES


Publisher = Callable[[LiveEstimate], None]
"""Sends an estimate out of the process; must not block (a lost link drops, never queues)."""
Observer = Callable[[LiveEstimate], None]
"""Sees every estimate after it was published (recorder, viewer); must not block."""
EventSink = Callable[[int, str, str], None]
"""``(t_ns, level, text)``: a watchdog event for the log."""


def watchdog_time_s(rate_hz: float, override_s: float | None = None) -> float:
    """The watchdog time: ``override_s`` or :data:`DEFAULT_WATCHDOG_PERIODS` nominal periods."""
    if override_s is not None:
        if not (math.isfinite(override_s) and override_s > 0):
            raise ValueError(f"watchdog time {override_s} s: expected a positive number")
        return float(override_s)
    return max(MIN_WATCHDOG_S, DEFAULT_WATCHDOG_PERIODS / float(rate_hz))


def geodesic_deg(quat_a: np.ndarray, quat_b: np.ndarray) -> float:
    """Angle (deg) between two unit quaternions."""
    d = abs(float(np.dot(quat_a, quat_b))) / (
        float(np.linalg.norm(quat_a)) * float(np.linalg.norm(quat_b))
    )
    return math.degrees(2.0 * math.acos(min(1.0, d)))


class JointStats:
    """Counters of one joint for the status line and the session's summary."""

    def __init__(self, sensor_count: int):
        self.readings = 0
        self.published = 0
        self.invalid = 0
        self.flagged_readings = np.zeros(sensor_count, np.int64)  # readings with sensor k flagged
        self.current_flagged = np.zeros(sensor_count, bool)
        self.latency_ns: list[int] = []  # reading received -> estimate handed on, every reading
        self.errors_deg: list[float] = []  # against the reference, every valid estimate with one
        self.max_gap_ns = 0
        self._recent: deque[tuple[int, int, float]] = deque()  # (receive_ns, latency_ns, error)
        self.invalid_episodes = 0
        self.refused: Counter[str] = Counter()  # readings refused, by why (stamp checks)
        self.stale_dropped = 0  # estimates too old to leave when they were ready
        self.no_usable_sensor = 0  # readings with no usable sensor (invalid at once)
        self.model_faults = 0  # non-finite model outputs (invalid)

    def add(self, est: LiveEstimate, gap_ns: int | None) -> None:
        if est.has_reading:
            self.readings += 1
            lat = est.sent_ns - est.receive_ns
            self.latency_ns.append(lat)
            flagged = est.sensor_flags != 0
            self.flagged_readings += flagged
            self.current_flagged = flagged
            if gap_ns is not None:
                self.max_gap_ns = max(self.max_gap_ns, gap_ns)
            self._recent.append((est.receive_ns, lat, est.error_deg if est.valid else math.nan))
            if est.valid and math.isfinite(est.error_deg):
                self.errors_deg.append(est.error_deg)
        self.published += 1
        self.invalid += not est.valid

    def recent(self, now_ns: int, window_s: float = STATUS_WINDOW_S) -> dict[str, float]:
        """Rate (Hz), latency p50/p99 (ms) and median error (deg) over the last ``window_s``."""
        start = now_ns - int(window_s * 1e9)
        while self._recent and self._recent[0][0] < start:
            self._recent.popleft()
        if not self._recent:
            return {"rate_hz": 0.0, "p50_ms": math.nan, "p99_ms": math.nan, "error_deg": math.nan}
        lat = np.array([r[1] for r in self._recent], float) / 1e6
        err = np.array([r[2] for r in self._recent], float)
        err = err[np.isfinite(err)]
        return {
            "rate_hz": len(self._recent) / window_s,
            "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)),
            "error_deg": float(np.median(err)) if len(err) else math.nan,
        }


class JointLoop:
    """One joint: every reading through the check and the model, watched by a watchdog."""

    def __init__(
        self,
        name: str,
        estimator: JointEstimator,
        check: ReadingCheck,
        *,
        rate_hz: float,
        watchdog_s: float | None = None,
        publisher: Publisher | None = None,
        observers: Sequence[Observer] = (),
        events: EventSink | None = None,
        clock: Callable[[], int] = steady_ns,
        reset_gap_s: float = RESET_GAP_S,
        max_future_s: float = MAX_FUTURE_S,
        link_delay_ns: Callable[[], int] | None = None,
    ):
        self.name = name
        self.estimator = estimator
        self.check = check
        self.sensor_count = estimator.sensor_count
        self.rate_hz = float(rate_hz)
        self.watchdog_s = watchdog_time_s(rate_hz, watchdog_s)
        self._watchdog_ns = int(round(self.watchdog_s * 1e9))
        self._period_ns = int(round(1e9 / self.rate_hz))
        self._reset_gap_ns = int(round(reset_gap_s * 1e9))
        self.publisher = publisher
        self.observers = list(observers)
        self.events = events
        self.clock = clock
        self.stats = JointStats(self.sensor_count)
        self._lock = threading.Lock()
        self._seq = 0
        self.started_ns = clock()
        self._last_receive_ns: int | None = None
        self._last_sample_ns: int | None = None
        self._last_usable_ns: int | None = None
        self._invalid_since_ns: int | None = None  # the current invalid stretch started here
        self._invalid_status = ""
        self._announced = False  # the current invalid stretch has had its warning
        self._last_invalid_sent_ns = 0
        self.status = "starting"
        self._max_future_ns = int(round(max_future_s * 1e9))
        # the publisher's link's usual round trip: an estimate must still be fresh on arrival
        self.link_delay_ns = link_delay_ns
        self._accepted_sample_ns: int | None = None  # the last stamp let through
        # (receive ns, receive - stamp) of recent readings, a running minimum over the window
        self._delivery: deque[tuple[int, int]] = deque()

    # -- readings (the joint's own thread)
    def _refusal(self, r: Reading) -> tuple[str, str] | None:
        """(kind, text) when the reading's stamp cannot be this joint's next one."""
        t = r.sample_ns
        if not isinstance(t, int | np.integer) or isinstance(t, bool):
            if not (isinstance(t, float) and math.isfinite(t)):
                return "stamp not finite", f"stamp {t!r} is no time"
            t = int(t)
        if t <= 0:
            return "stamp not a time", f"stamp {t} ns is no time"
        if t > r.receive_ns + self._max_future_ns:
            return (
                "stamp in the future",
                f"stamp {(t - r.receive_ns) / 1e9:.3g} s ahead of this host's clock "
                f"(more than {self._max_future_ns / 1e9:g} s; is the robot's clock in sync?)",
            )
        last = self._accepted_sample_ns
        if last is not None and t < last:
            return (
                "stamp before the previous",
                f"stamp {(last - t) / 1e9:.3g} s before the previous",
            )
        if last is not None and t == last:
            return "stamp repeated", "the previous reading's stamp again"
        return None

    def _refuse(self, kind: str, text: str, t_ns: int) -> None:
        self.stats.refused[kind] += 1
        n = self.stats.refused[kind]
        if self.events is not None and (n <= MAX_REFUSAL_EVENTS or n % 1000 == 0):
            self.events(
                t_ns, "WARNING", f"{self.name}: reading refused ({text}); {n} {kind} so far"
            )

    def _late_ns(self, r: Reading) -> int:
        """How much later than the joint's fastest recent delivery this reading arrived."""
        offset = r.receive_ns - int(r.sample_ns)
        d = self._delivery
        while d and d[-1][1] >= offset:  # a running minimum: keep increasing offsets only
            d.pop()
        d.append((r.receive_ns, offset))
        horizon = r.receive_ns - int(OFFSET_WINDOW_S * 1e9)
        while len(d) > 1 and d[0][0] < horizon:
            d.popleft()
        return max(offset - d[0][1], 0)

    def on_reading(self, r: Reading) -> LiveEstimate | None:
        """The estimate of one reading, or ``None``: its stamp was refused, or it is too old
        to leave (both counted)."""
        with self._lock:
            p = self._admit(r)
            if p is None:
                return None
            # a model whose sums overflow is caught below (not finite: "fault"), not warned about
            with np.errstate(over="ignore", invalid="ignore"):
                e = self.estimator.update(r.field_mT, ok=p.ok, target=r.target)
            est = self._judge(p, e)
            if est is not None:
                self._emit(est, p.gap)
            return est

    def _admit(self, r: Reading) -> _Admitted | None:
        """The reading's stamp checked, the stream reset after a gap, the reading check run:
        what the model is to be fed, or ``None`` (refused, counted). Under the lock."""
        refused = self._refusal(r)
        if refused is not None:
            self._refuse(*refused, r.receive_ns)
            return None
        self._accepted_sample_ns = int(r.sample_ns)
        late = self._late_ns(r)
        gap = None if self._last_receive_ns is None else r.receive_ns - self._last_receive_ns
        if gap is not None and gap > self._reset_gap_ns:
            self.estimator.reset()
            self.check.reset()
            self._last_usable_ns = None  # nothing usable in the new stream yet
        ok = self.check.update(r.field_mT, r.status, r.frame_counter)
        flags = np.asarray(self.check.flags, np.uint32).copy()
        return _Admitted(r, late, gap, ok, flags)

    def _judge(self, p: _Admitted, e: Any) -> LiveEstimate | None:
        """The model's estimate ``e`` of an admitted reading as the joint's estimate: invalid
        where no sensor was usable or the output not finite; ``None`` where it is too old to
        leave (dropped, counted). Under the lock."""
        r, late, flags = p.reading, p.late_ns, p.flags
        self._last_receive_ns, self._last_sample_ns = r.receive_ns, r.sample_ns
        if e.sensors_used > 0:
            self._last_usable_ns = r.receive_ns
        finite = e.finite  # the estimator's own word: NaN out, never a stand-in rotation
        if e.sensors_used == 0:
            # no usable sensor: whatever the model answers, it did not measure it
            self.stats.no_usable_sensor += 1
            est = self._invalid(
                "flagged",
                "no usable sensor in the reading",
                r.sample_ns,
                r.receive_ns,
                flags,
                has_reading=True,
            )
        elif not finite:
            self.stats.model_faults += 1
            est = self._invalid(
                "fault",
                "the model's output is not finite",
                r.sample_ns,
                r.receive_ns,
                flags,
                has_reading=True,
            )
        else:
            status = "ok" if e.sensors_used == self.sensor_count else "degraded"
            err = (
                geodesic_deg(e.quat, r.reference_quat) if r.reference_quat is not None else math.nan
            )
            est = LiveEstimate(
                self.name,
                self._seq,
                status,
                r.sample_ns,
                r.receive_ns,
                e.q,
                e.quat,
                float(e.std),
                int(e.sensors_used),
                flags,
                err,
            )
            self._valid_again(r.receive_ns)
        # too old to leave: dropped, not published (nothing stale goes out as current)
        age = self.clock() - r.receive_ns + late
        if self.link_delay_ns is not None:
            age += max(int(self.link_delay_ns() or 0), 0)
        if age > self._watchdog_ns:
            self.stats.stale_dropped += 1
            self._seq += 1
            n = self.stats.stale_dropped
            if self.events is not None and (n <= MAX_REFUSAL_EVENTS or n % 1000 == 0):
                self.events(
                    r.receive_ns,
                    "WARNING",
                    f"{self.name}: estimate dropped, its reading {age / 1e9:.3g} s old "
                    f"(watchdog {self.watchdog_s:.3g} s); {n} dropped so far",
                )
            return None
        return est

    # -- the watchdog (the session's watchdog thread)
    def check_watchdog(self, now_ns: int) -> LiveEstimate | None:
        """Publish an invalid estimate when no reading came for the watchdog time (and again
        every nominal period while none comes)."""
        recent = self._last_receive_ns  # read without the lock: a quick "not yet" (it only grows)
        if recent is not None and now_ns - recent < self._watchdog_ns:
            return None
        with self._lock:
            last = self._last_receive_ns if self._last_receive_ns is not None else self.started_ns
            quiet = now_ns - last
            if quiet < self._watchdog_ns:
                return None
            if self._invalid_since_ns is not None and self._invalid_status == "stale":
                if now_ns - self._last_invalid_sent_ns < self._period_ns:
                    return None
            # the stamp on the source's clock: its last sample time plus the time since
            sample = (self._last_sample_ns + quiet) if self._last_sample_ns is not None else now_ns
            first = self._last_receive_ns is None
            est = self._invalid(
                "stale",
                f"no readings since the start for {quiet / 1e9:.2f} s"
                if first
                else f"no readings for {quiet / 1e9:.2f} s",
                sample,
                now_ns,
                np.zeros(self.sensor_count, np.uint32),
                has_reading=False,
                announce=not first or quiet >= STARTUP_GRACE_S * 1e9,
            )
            self._emit(est, None)
            return est

    # -- internals (under the lock)
    def _invalid(
        self,
        status: str,
        reason: str,
        sample_ns: int,
        receive_ns: int,
        flags: np.ndarray,
        *,
        has_reading: bool,
        announce: bool = True,
    ) -> LiveEstimate:
        if self._invalid_since_ns is None or self._invalid_status != status:
            if self._invalid_since_ns is None:
                self.stats.invalid_episodes += 1
                self._invalid_since_ns = receive_ns
            self._invalid_status = status
            self._announced = False
        if announce and not self._announced and self.events is not None:
            self.events(
                receive_ns,
                "WARNING",
                f"{self.name}: {reason} (watchdog {self.watchdog_s:.3g} s); "
                "publishing invalid estimates",
            )
            self._announced = True
        self._last_invalid_sent_ns = receive_ns
        return LiveEstimate(
            self.name,
            self._seq,
            status,
            sample_ns,
            receive_ns,
            None,
            None,
            math.nan,
            0,
            flags,
            reason=reason,
            has_reading=has_reading,
        )

    def _valid_again(self, t_ns: int) -> None:
        if self._invalid_since_ns is None:
            return
        if self._announced and self.events is not None:
            lasted = (t_ns - self._invalid_since_ns) / 1e9
            self.events(
                t_ns,
                "INFO",
                f"{self.name}: estimates valid again after {lasted:.2f} s {self._invalid_status}",
            )
        self._invalid_since_ns = None
        self._invalid_status = ""
        self._announced = False

    def _emit(self, est: LiveEstimate, gap: int | None) -> None:
        self._seq += 1
        if self.publisher is not None:
            self.publisher(est)
        est.sent_ns = self.clock()
        self._sent(est, gap)

    def _sent(self, est: LiveEstimate, gap: int | None) -> None:
        """Counted and observed, once handed on (``est.sent_ns`` set)."""
        self.status = est.status
        self.stats.add(est, gap)
        for observe in self.observers:
            observe(est)


def estimate_together(
    loops: Sequence[JointLoop],
    readings: Sequence[Reading],
    group: EstimatorGroup,
    members: Sequence[int],
    outbox: Outbox | None = None,
) -> list[LiveEstimate | None]:
    """One reading each for several joints at once: ``loops[k]`` gets ``readings[k]``, its
    estimator being ``members[k]`` of ``group``. Every rule of :meth:`JointLoop.on_reading`
    holds per joint (its stamp check, the reading check, a reset after a gap, invalid where
    flagged or not finite, dropped when too old to leave); the models run as one batched
    update (:class:`~joint_calib.train.streaming.EstimatorGroup`), then every estimate is
    published, the outbox (if any) hands them on at once, and only then are they stamped sent
    and observed: their latency runs to the hand-on, not to a queue."""
    with contextlib.ExitStack() as locks:
        for lp in loops:
            locks.enter_context(lp._lock)
        admitted = [lp._admit(r) for lp, r in zip(loops, readings, strict=True)]
        due = [k for k, p in enumerate(admitted) if p is not None]
        with np.errstate(over="ignore", invalid="ignore"):
            models = group.update(
                [members[k] for k in due],
                [readings[k].field_mT for k in due],
                [admitted[k].ok for k in due],  # type: ignore[union-attr]
                [readings[k].target for k in due],
            )
        out: list[LiveEstimate | None] = [None] * len(loops)
        for k, e in zip(due, models, strict=True):
            out[k] = loops[k]._judge(admitted[k], e)  # type: ignore[arg-type]
        sending = [k for k, est in enumerate(out) if est is not None]
        if outbox is not None:
            outbox.hold()
        try:
            for k in sending:
                lp, est = loops[k], out[k]
                lp._seq += 1
                if lp.publisher is not None:
                    lp.publisher(est)  # type: ignore[arg-type]
        finally:
            if outbox is not None:
                outbox.flush()
        now = loops[0].clock() if loops else 0
        if outbox is not None:
            outbox.hold()  # what the observers send (the status beside each estimate) likewise
        try:
            for k in sending:
                est = out[k]
                est.sent_ns = now  # type: ignore[union-attr]
                loops[k]._sent(est, admitted[k].gap)  # type: ignore[arg-type, union-attr]
        finally:
            if outbox is not None:
                outbox.flush()
        return out


@dataclass
class SessionResult:
    wall_s: float
    stopped_by: str  # "duration", "signal", "error"
    stats: dict[str, JointStats] = field(default_factory=dict)


class LiveSession:
    """The joints pulling from their sources; one watchdog thread over all.

    ``together`` (default): the joints whose sources are :class:`PendingSource` (those of one
    rosbridge subscription, whose readings arrive in the same instant) share one estimating
    thread, which wakes when any of them has a reading and estimates every joint with one
    pending in one batched update (:func:`estimate_together`; a joint without a reading is not
    waited for), handing what they publish on through ``outbox`` at once. Every other joint,
    and every joint with ``together=False``, runs in its own thread (one wake-up and one update
    per reading).

    ``between_readings`` (if given) is called by an estimating thread once it is idle: after a
    joint's own thread has estimated what its source delivered, and on the shared thread once
    no reading has come for :data:`IDLE_SHARE` of the shortest period. What it does (a
    collection, the log's writes) then waits for no reading.

    ``run`` returns when ``stop`` is set or ``duration_s`` has passed; an exception in any thread
    stops the others and is raised here.
    """

    def __init__(
        self,
        loops: Sequence[JointLoop],
        sources: Sequence[ReadingSource],
        *,
        clock: Callable[[], int] = steady_ns,
        tick_s: float = WATCHDOG_TICK_S,
        together: bool = True,
        outbox: Outbox | None = None,
        between_readings: Callable[[], None] | None = None,
    ):
        if len(loops) != len(sources):
            raise ValueError("one source per joint")
        self.loops, self.sources = list(loops), list(sources)
        self.clock = clock
        self.tick_s = tick_s
        self.errors: list[BaseException] = []
        self.outbox = outbox
        pending = [
            k for k, src in enumerate(self.sources) if together and getattr(src, "pending", False)
        ]
        self.together = pending if len(pending) > 1 else []
        self.between_readings = between_readings
        self.idle_after_s = IDLE_SHARE / max([lp.rate_hz for lp in self.loops] or [1.0])

    def run(
        self,
        stop: threading.Event,
        *,
        duration_s: float | None = None,
        on_tick: Callable[[], Any] | None = None,
        tick_every_s: float = 0.5,
    ) -> SessionResult:
        t0 = time.monotonic()
        end = None if duration_s is None else t0 + duration_s
        for loop in self.loops:  # the watchdog counts from here, not from loading the models
            loop.started_ns = self.clock()
        threads = [
            threading.Thread(
                target=self._guard(self._pump, loop, src, stop),
                name=f"estimate-{loop.name}",
                daemon=True,
            )
            for k, (loop, src) in enumerate(zip(self.loops, self.sources, strict=True))
            if k not in self.together
        ]
        if self.together:
            threads.append(
                threading.Thread(
                    target=self._guard(self._pump_together, self.together, stop),
                    name="estimate-joints",
                    daemon=True,
                )
            )
        watched = [lp for k, lp in enumerate(self.loops) if k not in self.together]
        if watched:  # the joints estimated together are watched by their own thread
            threads.append(
                threading.Thread(
                    target=self._guard(self._watch, watched, stop),
                    name="estimate-watchdog",
                    daemon=True,
                )
            )
        collecting = contextlib.ExitStack()
        if self.between_readings is not None:
            collecting.enter_context(collections_between_readings())
        for th in threads:
            th.start()
        stopped_by = "signal"
        try:
            while not stop.is_set():
                wait = tick_every_s if end is None else min(tick_every_s, end - time.monotonic())
                if wait <= 0 or stop.wait(wait):
                    if not stop.is_set():
                        stopped_by = "duration"
                    break
                if on_tick is not None:
                    on_tick()
        finally:
            stop.set()
            for th in threads:
                th.join(timeout=5)
            collecting.close()
        if self.errors:
            raise self.errors[0]
        return SessionResult(
            time.monotonic() - t0, stopped_by, {lp.name: lp.stats for lp in self.loops}
        )

    def _guard(self, fn: Callable[..., None], *args: Any) -> Callable[[], None]:
        stop = args[-1]

        def run() -> None:
            try:
                fn(*args)
            except BaseException as exc:  # noqa: BLE001 - raised again in run()
                self.errors.append(exc)
                stop.set()

        return run

    def _pump(self, loop: JointLoop, source: ReadingSource, stop: threading.Event) -> None:
        between = self.between_readings
        while not stop.is_set():
            readings = source.read()
            for reading in readings:
                loop.on_reading(reading)
            if readings and between is not None:
                between()  # (the joint's next reading is a period away)

    def _pump_together(self, joints: list[int], stop: threading.Event) -> None:
        loops = [self.loops[k] for k in joints]
        sources = [cast(PendingSource, self.sources[k]) for k in joints]
        group = EstimatorGroup([lp.estimator for lp in loops])
        wake = Wake()
        for src in sources:
            src.wake_on(wake)
        queues: list[deque[Reading]] = [deque() for _ in joints]
        # this thread is also the joints' watchdog (every tick, between readings): a second
        # thread would contend for their locks and the interpreter at every tick, and while
        # this one is busy in a joint's update the watchdog would wait for its lock anyway
        next_tick = time.monotonic() + self.tick_s
        between, woken = self.between_readings, False
        while not stop.is_set():
            if not woken:
                wake.wait(min(max(next_tick - time.monotonic(), 0.0), READ_WAIT_S))
            woken, estimated = False, False
            if time.monotonic() >= next_tick:
                now = self.clock()
                for lp in loops:
                    lp.check_watchdog(now)
                next_tick = time.monotonic() + self.tick_s
            for q, src in zip(queues, sources, strict=True):
                q.extend(src.read_pending())
            # one reading per joint per round, oldest first: a burst of one joint's readings
            # interleaves with the others' instead of holding them up
            while any(queues):  # what was taken is estimated, at a stop too
                due = [k for k, q in enumerate(queues) if q]
                estimate_together(
                    [loops[k] for k in due],
                    [queues[k].popleft() for k in due],
                    group,
                    due,
                    self.outbox,
                )
                estimated = True
            if estimated and between is not None:
                # the joints' readings of one instant come within a fraction of a period: idle
                # once no other has come for a while (a reading that comes is estimated first)
                woken = wake.wait(self.idle_after_s)
                if not woken:
                    between()

    def _watch(self, loops: list[JointLoop], stop: threading.Event) -> None:
        while not stop.wait(self.tick_s):
            now = self.clock()
            for loop in loops:
                loop.check_watchdog(now)


def latency_summary(stats: Iterable[JointStats]) -> dict[str, float]:
    """p50 / p99 / max latency (ms) over every reading of every joint."""
    lat = np.concatenate([np.asarray(s.latency_ns, float) for s in stats] or [np.zeros(0)]) / 1e6
    if not len(lat):
        return {"readings": 0, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {
        "readings": int(len(lat)),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
    }
