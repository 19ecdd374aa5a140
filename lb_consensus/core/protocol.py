"""The local voting protocol (eq. Nat_7), its weights, measurements and the queue dynamics.

Pure numpy. Every function works for one agent (1-d arrays over its links) and, unchanged,
vectorised over agents and Monte Carlo replicas (leading axes), so the node and the
simulator run the same arithmetic.

Quantities, per directed link e = (j -> i) ("i hears j"):

- ``b_e``: the protocol weight b^{i,j} (rule ``paper``: p_j / p_i; ``unit``: 1;
  ``harmonic``: 2 p_j / (p_i + p_j), so that p_i b_e = 2 p_i p_j / (p_i + p_j) is symmetric);
- measured loads ``y_nb = y^{i,j} / p_j`` (neighbour, noisy and delayed) and
  ``y_own = y^{i,i} / p_i`` (own, noisy);
- the control in load units u_i = alpha_t sum_e b_e (y_nb - y_own) (eq. Nat_12's last term);
  in work units it is p_i u_i.

Two realisations (``Protocol.mode``):

- ``paper``: the fluid equations as the paper writes them (Nat_12): every agent changes
  its own queue by p_i u_i. With b_ij = p_j / p_i the sum over agents of p_i u_i is not 0:
  the protocol creates or destroys work (``fluid_work_imbalance`` measures it);
- ``jobs``: the term of link e is a flow of work f_e = alpha_t p_i b_e (y_nb - y_own) from j
  to i (negative: from i to j), realised by moving whole jobs. Work is conserved exactly,
  whatever the weights; with a weight p_i b_e symmetric in i and j the expected net change
  is a symmetric Laplacian of the loads, and consensus is at x* = sum q / sum p.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from lb_consensus.core.scenario import (NOISE_KINDS, NoiseKind, ScenarioError, WEIGHT_RULES,
                                        WeightRule)

__all__ = [
    'edge_weights', 'local_voting', 'local_voting_all', 'link_flows', 'net_flows',
    'fluid_work_imbalance', 'serve_fluid', 'noise', 'NOISE_KINDS',
]

# NOISE_KINDS: measurement.noise's values (defined with the NoiseKind Literal in core.scenario)


def edge_weights(rule: WeightRule, p_source: npt.ArrayLike, p_target: npt.ArrayLike
                 ) -> np.ndarray:
    """b^{i,j} for links j -> i, from the productivities of source j and target i."""
    p_source = np.asarray(p_source, dtype=float)
    p_target = np.asarray(p_target, dtype=float)
    if rule == 'paper':
        return p_source / p_target
    if rule == 'unit':
        return np.ones(np.broadcast(p_source, p_target).shape)
    if rule == 'harmonic':
        return 2.0 * p_source / (p_source + p_target)
    raise ScenarioError(f'protocol.weights: {rule!r} is not allowed; expected one of '
                        f'{", ".join(WEIGHT_RULES)}')


def local_voting(alpha: float, b: npt.ArrayLike, y_nb: npt.ArrayLike,
                 y_own: float | np.ndarray, open_mask: npt.ArrayLike | None = None) -> float:
    """One agent's control u_i = alpha sum_j b_ij (y_ij - y_ii), in load units (Nat_7).

    ``b``, ``y_nb`` (and ``open_mask``, which links are open this tick) run over the
    agent's in-links; ``y_own`` is its own measured load.
    """
    terms = np.asarray(b) * (np.asarray(y_nb, dtype=float) - y_own)
    if open_mask is not None:
        terms = np.where(open_mask, terms, 0.0)
    return float(alpha * terms.sum())


def local_voting_all(alpha: float | np.ndarray, b: np.ndarray, y_nb: np.ndarray,
                     y_own_target: np.ndarray | float, targets: np.ndarray, n: int,
                     open_mask: np.ndarray | None = None) -> np.ndarray:
    """u for all agents at once: the same sum as ``local_voting``, over links grouped by target.

    ``b``, ``y_nb``, ``y_own_target`` (the target's own measured load, per link) and
    ``open_mask`` have shape (..., E); the result has shape (..., n). ``alpha`` broadcasts
    over the leading axes.
    """
    terms = b * (y_nb - y_own_target)
    if open_mask is not None:
        terms = np.where(open_mask, terms, 0.0)
    return np.asarray(alpha)[..., None] * _sum_by(terms, targets, n) if np.ndim(alpha) \
        else alpha * _sum_by(terms, targets, n)


def link_flows(alpha: float | np.ndarray, p_target: np.ndarray | float, b: np.ndarray,
               y_nb: np.ndarray, y_own_target: np.ndarray | float,
               open_mask: np.ndarray | None = None) -> np.ndarray:
    """Work to move on each link j -> i this tick (jobs mode): f = alpha p_i b (y_nb - y_own).

    Positive: from source j to target i; negative: from i to j. Closed links move nothing.
    """
    f = np.asarray(alpha)[..., None] * (p_target * b * (y_nb - y_own_target)) \
        if np.ndim(alpha) else alpha * (p_target * b * (y_nb - y_own_target))
    if open_mask is not None:
        f = np.where(open_mask, f, 0.0)
    return f


def net_flows(flows: np.ndarray, sources: np.ndarray, targets: np.ndarray, n: int
              ) -> np.ndarray:
    """Net work each agent gains from link flows: in at targets, out at sources (sums to 0)."""
    return _sum_by(flows, targets, n) - _sum_by(flows, sources, n)


def fluid_work_imbalance(u_load: np.ndarray, p: np.ndarray) -> np.ndarray:
    """sum_i p_i u_i: work the fluid (paper) protocol creates (> 0) or destroys in a tick."""
    return (np.asarray(u_load) * p).sum(axis=-1)


def serve_fluid(q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Serve p work units from each queue (never more than it holds): (new q, work served)."""
    served = np.minimum(q, p)
    return q - served, served


def noise(rng: np.random.Generator, kind: NoiseKind, sigma: float, shape: int | tuple[int, ...]
          ) -> np.ndarray | float:
    """Centred measurement noise with standard deviation ``sigma`` (A2a)."""
    if kind == 'none' or sigma == 0.0:
        return 0.0
    if kind == 'normal':
        return rng.normal(0.0, sigma, shape)
    if kind == 'uniform':
        half = sigma * np.sqrt(3.0)
        return rng.uniform(-half, half, shape)
    raise ScenarioError(f'measurement.noise: {kind!r} is not allowed; expected one of '
                        f'{", ".join(NOISE_KINDS)}')


def _sum_by(values: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
    """Sum ``values`` (..., E) into (..., n) bins by ``index`` (E,), over any leading axes."""
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        return np.bincount(index, weights=values, minlength=n)
    lead = values.shape[:-1]
    flat = values.reshape(-1, values.shape[-1])
    rows = flat.shape[0]
    idx = (np.arange(rows)[:, None] * n + index[None, :]).ravel()
    out = np.bincount(idx, weights=flat.ravel(), minlength=rows * n)
    return out.reshape(*lead, n)
