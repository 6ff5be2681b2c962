"""Seeded randomness for the simulator that does not depend on how time is cut into blocks.

Every random quantity is addressed by *what* it is (a stream key) and *where* it is (a sample
index, or a time chunk), never by the order of calls: a draw for sample ``n`` comes from the
generator of the fixed-size chunk holding ``n``. So the same seed gives the same readings whether
the recorder asks for 20 ms or 1 s blocks, and the sources can run in any thread order.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def seed_key(seed: int) -> int:
    """Non-negative entropy for :class:`numpy.random.SeedSequence` (negative
    seeds stay distinct)."""
    seed = int(seed)
    return seed if seed >= 0 else (1 << 64) + seed


def rng_for(seed: int, *keys: int) -> np.random.Generator:
    """An independent generator for ``(seed, *keys)``."""
    return np.random.default_rng(np.random.SeedSequence([seed_key(seed), *[int(k) for k in keys]]))


Draw = Callable[[np.random.Generator, int], dict[str, np.ndarray]]


class IndexedDraws:
    """Per-sample random draws addressed by sample index (``n >= 0``).

    ``draw(rng, n)`` returns a dict of arrays with leading length ``n``; chunk ``c`` (samples
    ``c·chunk … (c+1)·chunk − 1``) is drawn from ``rng_for(seed, stream, c)``. A few recent
    chunks are cached since sources read forward in time.
    """

    def __init__(self, seed: int, stream: int, draw: Draw, chunk: int = 4096, cache: int = 4):
        self.seed, self.stream, self.draw, self.chunk = seed, stream, draw, int(chunk)
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cache_size = cache

    def _chunk(self, c: int) -> dict[str, np.ndarray]:
        got = self._cache.get(c)
        if got is None:
            got = self.draw(rng_for(self.seed, self.stream, c), self.chunk)
            self._cache[c] = got
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(c)
        return got

    def take(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Draws for arbitrary sample indices ``idx`` (any order, repeats allowed)."""
        idx = np.asarray(idx, dtype=np.int64)
        if np.any(idx < 0):
            raise ValueError("sample indices must be >= 0")
        chunks = idx // self.chunk
        out: dict[str, np.ndarray] | None = None
        for c in np.unique(chunks):
            data = self._chunk(int(c))
            sel = chunks == c
            local = idx[sel] - c * self.chunk
            if out is None:
                out = {
                    k: np.empty((len(idx),) + v.shape[1:], dtype=v.dtype) for k, v in data.items()
                }
            for k, v in data.items():
                out[k][sel] = v[local]
        if out is None:  # empty request: shapes from a probe chunk
            data = self._chunk(0)
            out = {k: v[:0].copy() for k, v in data.items()}
        return out

    def range(self, n0: int, n1: int) -> dict[str, np.ndarray]:
        return self.take(np.arange(max(n0, 0), max(n1, 0), dtype=np.int64))


@dataclass
class SmoothSignal:
    """A smooth random signal: a sum of a few sinusoids with random frequencies and phases.

    Frequencies are drawn in ``[0.5, 1.5] / period_s``; weights sum to ``amplitude`` in absolute
    value, so ``|signal| <= amplitude`` everywhere. Vectorised over time and channels.
    """

    freq_hz: np.ndarray  # (C, dim)
    phase: np.ndarray  # (C, dim)
    weight: np.ndarray  # (C, dim)

    @classmethod
    def draw(
        cls,
        rng: np.random.Generator,
        dim: int,
        amplitude: float | np.ndarray,
        period_s: float,
        components: int = 3,
    ) -> SmoothSignal:
        freq = rng.uniform(0.5, 1.5, (components, dim)) / period_s
        phase = rng.uniform(0.0, 2 * np.pi, (components, dim))
        w = rng.uniform(0.5, 1.0, (components, dim))
        w = w / w.sum(axis=0, keepdims=True) * np.asarray(amplitude, dtype=float)
        return cls(freq, phase, w)

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        arg = 2 * np.pi * t[:, None, None] * self.freq_hz[None] + self.phase[None]
        return np.sum(self.weight[None] * np.sin(arg), axis=1)

    def to_dict(self) -> dict[str, list]:
        return {
            "freq_hz": self.freq_hz.tolist(),
            "phase_rad": self.phase.tolist(),
            "weight": self.weight.tolist(),
        }


class PoissonEvents:
    """Events of a Poisson process in continuous time ``t >= 0`` (s since the session start).

    Time is cut into chunks of ``chunk_s``; chunk ``c`` draws its events from
    ``rng_for(seed, stream, c)``: start times uniform in the chunk, plus whatever ``marks`` draws
    per event (durations, axes, …).
    """

    def __init__(self, seed: int, stream: int, rate_hz: float, marks: Draw, chunk_s: float = 32.0):
        self.seed, self.stream, self.rate_hz, self.marks, self.chunk_s = (
            seed,
            stream,
            float(rate_hz),
            marks,
            float(chunk_s),
        )
        self._cache: dict[int, dict[str, np.ndarray]] = {}

    def _chunk(self, c: int) -> dict[str, np.ndarray]:
        got = self._cache.get(c)
        if got is None:
            rng = rng_for(self.seed, self.stream, c)
            n = int(rng.poisson(self.rate_hz * self.chunk_s)) if self.rate_hz > 0 else 0
            start = np.sort(c * self.chunk_s + rng.uniform(0.0, self.chunk_s, n))
            got = {"start_s": start} | self.marks(rng, n)
            if len(self._cache) > 64:
                self._cache.pop(min(self._cache))
            self._cache[c] = got
        return got

    def between(self, t0: float, t1: float) -> dict[str, np.ndarray]:
        """All events that start in ``[t0, t1)`` (``t0`` may be negative: clipped to 0)."""
        t0 = max(t0, 0.0)
        if t1 <= t0 or self.rate_hz <= 0:
            return {"start_s": np.zeros(0)} | self.marks(np.random.default_rng(0), 0)
        parts = [
            self._chunk(c)
            for c in range(int(t0 // self.chunk_s), int(np.ceil(t1 / self.chunk_s)) + 1)
        ]
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        keep = (out["start_s"] >= t0) & (out["start_s"] < t1)
        return {k: v[keep] for k, v in out.items()}


class RenewalProcess:
    """Event times of a renewal process, addressed by event index ``m >= 0`` (int ns since the
    session start): ``t_m = d_0 + … + d_m``.

    The intervals of chunk ``c`` (events ``c·chunk … (c+1)·chunk − 1``) come from
    ``rng_for(seed, stream, c)`` via ``draw(rng, n)`` (seconds, ``> 0``); a chunk's start is the
    sum of every earlier chunk, kept once computed (one integer per chunk), so the times do not
    depend on the order or size of the requests.
    """

    def __init__(
        self,
        seed: int,
        stream: int,
        draw: Callable[[np.random.Generator, int], np.ndarray],
        chunk: int = 4096,
        cache: int = 4,
    ):
        self.seed, self.stream, self.draw, self.chunk = seed, stream, draw, int(chunk)
        self._starts: list[int] = [0]  # start of chunk c (ns), known for c < len
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_size = cache

    def _intervals_ns(self, c: int) -> np.ndarray:
        d = np.asarray(self.draw(rng_for(self.seed, self.stream, c), self.chunk), dtype=float)
        return np.maximum(np.round(d * 1e9), 1).astype(np.int64)

    def _extend(self) -> None:
        k = len(self._starts) - 1
        self._starts.append(self._starts[k] + int(self._intervals_ns(k).sum()))

    def _chunk(self, c: int) -> np.ndarray:
        got = self._cache.get(c)
        if got is not None:
            self._cache.move_to_end(c)
            return got
        while len(self._starts) <= c:  # sums of the chunks before c, in order, once
            self._extend()
        got = self._starts[c] + np.cumsum(self._intervals_ns(c))
        self._cache[c] = got
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return got

    def times_ns(self, idx: np.ndarray) -> np.ndarray:
        """Times of events ``idx`` (non-negative, any order)."""
        idx = np.asarray(idx, dtype=np.int64)
        out = np.empty(len(idx), dtype=np.int64)
        chunks = idx // self.chunk
        for c in np.unique(chunks):
            sel = chunks == c
            out[sel] = self._chunk(int(c))[idx[sel] - c * self.chunk]
        return out

    def first_at_or_after(self, t_ns: int) -> int:
        """The index of the first event at or after ``t_ns``."""
        while self._starts[-1] < t_ns:
            self._extend()
        # chunk c holds the events in (starts[c], starts[c + 1]]
        c = max(int(np.searchsorted(self._starts, t_ns, side="left")) - 1, 0)
        return c * self.chunk + int(np.searchsorted(self._chunk(c), t_ns, side="left"))

    def between(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """Indices of the events in ``[t0_ns, t1_ns)``."""
        m0 = self.first_at_or_after(t0_ns)
        m1 = self.first_at_or_after(t1_ns)
        return np.arange(m0, max(m0, m1), dtype=np.int64)
