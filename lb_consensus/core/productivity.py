"""Measured productivity: an agent's p_i estimated from its worker's completions (no ROS).

An agent with a real executor (``executor: action``) and ``productivity_source: measured``
uses, instead of its configured p_i, the rate its worker actually runs jobs at, in work units
per tick (a work unit is one tick of an agent of productivity 1):

* every job that ended SUCCEEDED gives a sample (cost, run time in ticks: the worker's
  ``finished - started`` over the tick period) at the tick its outcome arrived;
* the estimate is the **ratio of sums over a sliding window** of the last ``window`` ticks:
  sum(cost) / sum(run ticks) of the samples that arrived in ticks (now - window, now].
  Run times add up per job, so with ``worker_concurrency`` c (c jobs on the worker at once,
  each at the worker's speed) the busy time counted is the slots', and a steady worker gives
  its speed, not c times it;
* the window moves at every tick's end (``tick``) and at every sample; before the first
  sample, and while no sample is in the window (an idle worker), the estimate keeps its
  last value (at start: the configured p);
* it is clamped to [p / tolerance, p * tolerance] around the configured p: the range the
  neighbours accept (``AgentCore.on_load``), so a glitch (a job whose stamps are off) never
  makes the agent's loads refused. A failed, cancelled or timed-out job, or one without a
  positive run time, gives no sample.

**Tracking time.** A sleep worker fixes a job's run time when it starts it. After its
speed changes from s to s' at tick t0 (productivities p = s T and p' = s' T, T the tick
period), the jobs started before t0 have ended by t0 + cost_max / p, so from tick
t0 + cost_max / p + window on every sample in the window is a job run wholly at s': the
estimate is then p' (within the stamps' jitter), and it passes within 10 % of p' earlier.
``tracking_ticks(window, cost_max, p, p')`` = window + ceil(cost_max / min(p, p')) + 1 (one
tick for the outcome to arrive) bounds it for either direction of change, for a worker
kept busy (an idle one gives no samples, and the estimate waits for them).
"""

from __future__ import annotations

from collections import deque
import math
from typing import Any

__all__ = ['SOURCES', 'ProductivityEstimator', 'tracking_ticks']

# where an agent's p_i comes from: the scenario's, or measured from its worker
SOURCES = ('configured', 'measured')


def tracking_ticks(window: int, cost_max: float, p_old: float, p_new: float) -> int:
    """Ticks after a speed change (productivity ``p_old`` -> ``p_new``) until the estimate
    rests on jobs run at the new speed alone: the window, the longest job's run time at the
    slower of the two, one tick for its outcome to arrive."""
    return int(window) + math.ceil(cost_max / min(p_old, p_new)) + 1


class ProductivityEstimator:
    """The worker's rate in work units per tick, over a sliding window of ticks."""

    def __init__(self, configured: float, *, window: int = 20, tolerance: float = 4.0) -> None:
        if not (math.isfinite(configured) and configured > 0):
            raise ValueError(f'productivity estimator: configured p {configured!r} is not a '
                             'finite number > 0')
        if int(window) != window or window < 1:
            raise ValueError(f'productivity estimator: window {window!r} is not an integer '
                             '>= 1 (ticks)')
        if not (math.isfinite(tolerance) and tolerance >= 1.0):
            raise ValueError(f'productivity estimator: tolerance {tolerance!r} is not a '
                             'finite factor >= 1')
        self.configured = float(configured)
        self.window = int(window)
        self.tolerance = float(tolerance)
        self.value = self.configured
        self.samples = 0  # samples taken in all
        self._window: deque[tuple[int, float, float]] = deque()  # (tick, cost, run ticks)

    @property
    def low(self) -> float:
        return self.configured / self.tolerance

    @property
    def high(self) -> float:
        return self.configured * self.tolerance

    def observe(self, tick: int, cost: float, run_ticks: float) -> bool:
        """A job of ``cost`` work units that ran ``run_ticks`` ticks, its outcome heard in
        ``tick``; False (and no change) for a sample that is not usable."""
        if not (math.isfinite(cost) and cost > 0 and math.isfinite(run_ticks) and
                run_ticks > 0):
            return False
        self._window.append((int(tick), float(cost), float(run_ticks)))
        self.samples += 1
        self._update(tick)
        return True

    def tick(self, tick: int) -> float:
        """The end of ``tick`` (the agent's finish): the samples older than the window
        leave it; the estimate, from the samples left (unchanged if none is)."""
        self._update(tick)
        return self.value

    def _update(self, tick: int) -> None:
        while self._window and self._window[0][0] <= tick - self.window:
            self._window.popleft()
        if not self._window:
            return  # idle: the last estimate stands
        cost = sum(c for _, c, _ in self._window)
        run = sum(r for _, _, r in self._window)
        self.value = min(max(cost / run, self.low), self.high)

    def snapshot(self) -> dict[str, Any]:
        """The state as JSON-able data (the journal)."""
        return {'value': self.value, 'samples': self.samples,
                'window': [list(s) for s in self._window]}

    def restore(self, snap: dict[str, Any]) -> None:
        self.value = min(max(float(snap['value']), self.low), self.high)
        self.samples = int(snap['samples'])
        self._window = deque((int(t), float(c), float(r)) for t, c, r in snap['window'])
