"""Ensemble bands of the simulator: per-tick mean and pointwise quantiles over R replicas.

``simulate_ensemble(scenario, replicas=R, ticks=T, mode=..., seed=..., workers=W)`` runs
``sim.simulate`` and returns the run with its bands; ``ensemble_bands(result)`` computes the
bands of any run. Per tick, over the replicas, the mean and the 1, 5, 95 and 99 % quantiles
(numpy's default, linear interpolation; the order ``STATS`` along axis 1) of

- every agent's load x_i at the recorded ticks: ``loads`` (K, 5, n), K = len(record_ticks);
- Err(t) (``err``) and |D(t)| (``max_dev``): (T+1, 5);
- ||x_t - xbar(tau_t)||^2, each replica against the averaged model's trajectory
  (``theory.averaged_trajectory``, the reference of ``SimResult.theory``): ``distance``
  (T+1, 5), None without redistribution (there is no averaged model to compare with).

The pooled floor: per replica the mean of Err(t)^2 over the last ``FLOOR_TICKS`` ticks, then
its mean over the replicas and its 5-95 % range across them. ``SimBands.coverage`` gives the
share of another run's (tick, agent) loads inside a band (by default the 1-99 % one).

The numbers depend on the scenario, its seed and R only: not on ``workers`` (see
``sim.simulate``). Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from lb_consensus.core.scenario import Mode, NoiseSampling, Scenario, ScenarioError
from lb_consensus.core.sim import BandsSummary, SimResult, simulate

__all__ = ['STATS', 'QUANTILES', 'FLOOR_TICKS', 'SimBands', 'Ensemble', 'ensemble_bands',
           'simulate_ensemble']

STATS = ('mean', 'q01', 'q05', 'q95', 'q99')  # the band arrays' axis 1
QUANTILES = (0.01, 0.05, 0.95, 0.99)  # the quantiles of STATS[1:]
FLOOR_TICKS = 50  # the pooled floor averages Err^2 over the last ticks
RTOL = 1e-6  # relative slack of a band in ``SimBands.inside`` (float32 records: 6e-8)


@dataclass
class SimBands:
    """A run's bands over its replicas; band arrays have ``STATS`` along axis 1."""

    scenario: str
    mode: Mode
    seed: int
    replicas: int
    ticks: int
    record_ticks: np.ndarray  # (K,) the ticks of ``loads``
    loads: np.ndarray  # (K, 5, n) the agents' loads
    err: np.ndarray  # (T+1, 5) Err(t)
    max_dev: np.ndarray  # (T+1, 5) |D(t)|
    distance: np.ndarray | None  # (T+1, 5) ||x_t - xbar(tau_t)||^2; None: no averaged model
    floor_replicas: np.ndarray  # (R,) mean of Err^2 over the last floor_ticks ticks
    floor: float  # floor_replicas' mean (the pooled floor)
    floor_q05: float  # floor_replicas' 5 % quantile
    floor_q95: float  # floor_replicas' 95 % quantile
    floor_ticks: int  # the ticks the floor averages over (the last ones)

    def stat(self, name: str) -> int:
        """Index of a statistic ('mean', 'q01', ...) along the band arrays' axis 1."""
        if name not in STATS:
            raise ValueError(f'band: {name!r} is not allowed; expected one of '
                             f'{", ".join(STATS)}')
        return STATS.index(name)

    def inside(self, ticks: npt.ArrayLike, loads: npt.ArrayLike, *, low: str = 'q01',
               high: str = 'q99') -> np.ndarray:
        """Which (tick, agent) loads (len(ticks), n) of another run lie in [low, high].

        ``ticks`` must be among ``record_ticks``; the result is a bool array like ``loads``.
        The band is widened by ``RTOL`` of the value: where every replica has the same load
        (tick 0), another run's load differs in the last bits of the float32 records.
        """
        t = np.asarray(ticks, dtype=np.int64).reshape(-1)
        x = np.asarray(loads, dtype=float)
        if x.shape != (t.size, self.loads.shape[2]):
            raise ValueError(f'loads: expected shape ({t.size}, {self.loads.shape[2]}) '
                             f'(ticks, agents), got {x.shape}')
        row = np.searchsorted(self.record_ticks, t)
        row = np.minimum(row, len(self.record_ticks) - 1)
        missing = self.record_ticks[row] != t
        if missing.any():
            raise ValueError(f'ticks: {int(t[missing][0])} is not a recorded tick of the '
                             f'bands (0..{self.ticks}, every '
                             f'{_every(self.record_ticks)})')
        lo = self.loads[row, self.stat(low)]
        hi = self.loads[row, self.stat(high)]
        slack = RTOL * np.maximum(np.abs(lo), np.abs(hi))
        return (x >= lo - slack) & (x <= hi + slack)

    def coverage(self, ticks: npt.ArrayLike, loads: npt.ArrayLike, *, low: str = 'q01',
                 high: str = 'q99') -> float:
        """The share of (tick, agent) points of ``loads`` inside the band [low, high]."""
        mask = self.inside(ticks, loads, low=low, high=high)
        return float(mask.mean()) if mask.size else float('nan')

    def arrays(self) -> dict[str, np.ndarray]:
        """The sim.npz keys of the bands (``band_stats`` names axis 1 of the others)."""
        out = {'band_stats': np.array(STATS), 'band_quantiles': np.array(QUANTILES),
               'band_loads': self.loads, 'band_err': self.err, 'band_max_dev': self.max_dev,
               'band_floor_replicas': self.floor_replicas}
        if self.distance is not None:
            out['band_distance'] = self.distance
        return out

    def summary(self) -> BandsSummary:
        """Where the bands are (sim.npz keys) and the pooled floor, for summary.json."""
        return {'file': 'sim.npz', 'stats': list(STATS),
                'arrays': [k for k in self.arrays() if k not in ('band_stats',
                                                                 'band_quantiles')],
                'floor': self.floor, 'floor_q05': self.floor_q05,
                'floor_q95': self.floor_q95, 'floor_ticks': self.floor_ticks}


@dataclass
class Ensemble:
    """``simulate_ensemble``'s answer: the run (with ``result.bands`` set) and its bands."""

    result: SimResult
    bands: SimBands


def _every(ticks: np.ndarray) -> int:
    return int(ticks[1] - ticks[0]) if len(ticks) > 1 else 1


def _band(values: np.ndarray) -> np.ndarray:
    """(T, R, ...) -> (T, 5, ...): the mean and the quantiles over axis 1 (float64).

    The quantiles are np.quantile's (method 'linear', the same lerp) read off one sort
    along the replicas: 4x faster than np.quantile on the loads of a large run.
    """
    v = np.asarray(values, dtype=float)
    if np.isnan(v).any():  # np.quantile's NaN rule (NaN out), not the sort's (NaN last)
        q = np.quantile(v, QUANTILES, axis=1)
        return np.concatenate((v.mean(axis=1)[None], q), axis=0).swapaxes(0, 1)
    s = np.sort(np.moveaxis(v, 1, -1), axis=-1)  # (T, ..., R)
    last = s.shape[-1] - 1
    out = [v.mean(axis=1)]
    for q in QUANTILES:
        pos = q * last
        lo = int(np.floor(pos))
        hi, t = min(lo + 1, last), pos - lo
        a, b = s[..., lo], s[..., hi]
        diff = b - a  # numpy's _lerp: from the nearer end
        out.append(b - diff * (1 - t) if t >= 0.5 else a + diff * t)
    return np.stack(out, axis=1)


def ensemble_bands(result: SimResult) -> SimBands:
    """The bands of a run over its replicas (any R >= 1; R = 1 gives degenerate bands)."""
    err = result.metrics['err']
    window = min(FLOOR_TICKS, err.shape[0])
    floor_r = np.mean(err[-window:] ** 2, axis=0)
    fq = np.quantile(floor_r, (0.05, 0.95))
    th = result.theory
    return SimBands(
        scenario=result.scenario.name, mode=result.mode, seed=result.seed,
        replicas=result.replicas, ticks=result.ticks, record_ticks=result.record_ticks,
        loads=_band(result.loads), err=_band(err), max_dev=_band(result.metrics['max_dev']),
        distance=None if th is None else _band(th['distance']), floor_replicas=floor_r,
        floor=float(floor_r.mean()), floor_q05=float(fq[0]), floor_q95=float(fq[1]),
        floor_ticks=window)


def simulate_ensemble(scenario: Scenario, *, replicas: int, ticks: int | None = None,
                      mode: Mode | None = None, seed: int | None = None, workers: int = 1,
                      redistribution: bool = True, record_every: int = 1,
                      progress: bool = False, noise_sampling: NoiseSampling = 'auto',
                      **options: Any) -> Ensemble:
    """Run ``replicas`` replicas of ``scenario`` (``seed`` overrides its seed) and band them.

    The rest as ``sim.simulate`` (``options``: its other keywords); the theory comparison
    is always on, for the ``distance`` band. Same scenario, seed and R: the same numbers,
    with any ``workers``.
    """
    if replicas < 1:
        raise ScenarioError(f'replicas: {replicas!r} is not allowed; expected an integer '
                            '>= 1')
    if seed is not None:
        scenario = scenario.with_changes(seed=int(seed))
    result = simulate(scenario, mode=mode, replicas=replicas, ticks=ticks,
                      redistribution=redistribution, record_every=record_every,
                      progress=progress, noise_sampling=noise_sampling, theory=True,
                      workers=workers, **options)
    result.bands = ensemble_bands(result)
    return Ensemble(result=result, bands=result.bands)
