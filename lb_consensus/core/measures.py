"""Measures of a run's trajectory that the paper's claims are stated in."""

from __future__ import annotations

import numpy as np

__all__ = ['measured_time_to_consensus', 'mean_square_floor']


def measured_time_to_consensus(loads: np.ndarray, eps: float) -> int | None:
    """First tick from which the run stays in mean-square eps-consensus; None: never.

    ``loads`` has shape (T+1, n) for one run or (T+1, R, n) for R replicas: the paper's
    mean-square eps-consensus asks E||x_i - x*||^2 <= eps for all i (the mean is over
    replicas). With service the common value drifts (-1 per tick), so x* is the network
    mean at t.
    """
    loads = loads if loads.ndim == 3 else loads[:, None, :]
    dev2 = ((loads - loads.mean(axis=2, keepdims=True)) ** 2).mean(axis=1).max(axis=1)
    bad = np.nonzero(dev2 > eps)[0]
    if bad.size == 0:
        return 0
    first = int(bad[-1]) + 1
    return first if first < len(loads) else None


def mean_square_floor(loads: np.ndarray, tail: int = 50) -> float:
    """max_i E(x_i - mean x)^2 over the last ``tail`` ticks: the level noise and delay leave."""
    loads = loads if loads.ndim == 3 else loads[:, None, :]
    dev2 = ((loads - loads.mean(axis=2, keepdims=True)) ** 2).mean(axis=1).max(axis=1)
    return float(dev2[-tail:].mean())
