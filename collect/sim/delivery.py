"""How simulated magnetic readings reach the host: directly, or through a sensor bus and ROS.

``direct`` (the default rig): every conversion arrives once, a transport delay plus a small
jitter after it was taken, in order. ``bus-ros`` (``[sim.delivery] kind = "bus-ros"``), the
robot's legacy path: the device publishes the newest conversion at random instants, a gamma
renewal process whose mean and std the rig gives (the host-side figures of a real recording are
the guide: Roboy's 2018 text logs show about 33 new readings per second with a period std of
about 17 ms and gaps up to about 110 ms); each message then needs a random latency and overtakes
none before it. So the host sees readings late (the latency), in bursts (a late message holds
back those behind it, which then arrive together) and repeated (two publishes within one
conversion carry the same reading).

Everything is addressed by index (publish ``m``, conversion ``n``) through
:mod:`~joint_calib.collect.sim.noise`, so the deliveries do not depend on how time is cut into
blocks.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from joint_calib.rig import SimDeliveryConfig

from .noise import IndexedDraws, RenewalProcess

STREAM_DELIVERY = 0x220
STREAM_DELIVERY_LATENCY = 0x221
HANDOVER_NS = 20_000  # a ROS callback takes some µs: queued messages reach the host in sequence


class BusRosDelivery:
    """Publishes of the newest conversion, received late through a FIFO queue."""

    def __init__(
        self, cfg: SimDeliveryConfig, seed: int, start_ns: int, first_ns: int, period_ns: float
    ):
        self.cfg = cfg
        self.start_ns = int(start_ns)  # publish times count from here
        self.first_ns = int(first_ns)  # host time of conversion 0
        self.period_ns = float(period_ns)  # between conversions
        mean, std = float(cfg.interval_mean_s), float(cfg.interval_std_s)
        shape, scale = (mean / std) ** 2, std**2 / mean
        cap = float(cfg.max_interval_s)

        def intervals(rng: np.random.Generator, n: int) -> np.ndarray:
            return np.minimum(rng.gamma(shape, scale, n), cap)

        self.publishes = RenewalProcess(seed, STREAM_DELIVERY, intervals)
        self.lat0_ns = int(round(cfg.latency_s.min * 1e9))
        self.lat1_ns = int(round(cfg.latency_s.max * 1e9))
        self._latency = IndexedDraws(
            seed, STREAM_DELIVERY_LATENCY, lambda rng, n: {"u": rng.random(n)}
        )

    def _arrivals(self, m: np.ndarray) -> np.ndarray:
        """Host arrival times of publishes ``m`` (consecutive indices): the running maximum of
        publish + latency (a FIFO queue), exact from a look-back that no earlier message can
        reach past."""
        if len(m) == 0:
            return np.zeros(0, np.int64)
        s0 = int(self.publishes.times_ns(m[:1])[0])
        back = self.publishes.first_at_or_after(s0 - (self.lat1_ns - self.lat0_ns))
        full = np.arange(min(back, int(m[0])), int(m[-1]) + 1, dtype=np.int64)
        s = self.start_ns + self.publishes.times_ns(full)
        lat = self.lat0_ns + np.round(
            self._latency.take(full)["u"] * (self.lat1_ns - self.lat0_ns)
        ).astype(np.int64)
        h = np.maximum.accumulate(s + lat)
        # messages let out of the queue together are handed over one after another
        i = np.arange(len(h))
        run_start = np.maximum.accumulate(np.where(np.r_[True, h[1:] != h[:-1]], i, 0))
        h = np.maximum.accumulate(h + (i - run_start) * HANDOVER_NS)
        return h[len(full) - len(m) :]

    def between(self, w0: int, w1: int) -> tuple[np.ndarray, np.ndarray]:
        """``(conversion index, host arrival ns)`` of every message received in ``[w0, w1)``."""
        # an arrival lies within [publish + latency min, publish + latency max]
        m = self.publishes.between(
            w0 - self.lat1_ns - self.start_ns, w1 - self.lat0_ns - self.start_ns
        )
        arrive = self._arrivals(m)
        publish = self.start_ns + self.publishes.times_ns(m)
        conversion = np.floor((publish - self.first_ns) / self.period_ns).astype(np.int64)
        sel = (arrive >= w0) & (arrive < w1) & (conversion >= 0)
        return conversion[sel], arrive[sel]

    def describe(self) -> dict[str, Any]:
        return {"kind": "bus-ros"} | self.cfg.model_dump(mode="json")
