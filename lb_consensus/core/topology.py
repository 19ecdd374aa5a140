"""The switching network E_t for one tick: which links of E_max are open (A2b).

Pure numpy; the TopologyManager node publishes what ``draw_links`` returns, tick by tick.
(The simulator draws the same distribution for R replicas at once, in its own layout.)
"""

from __future__ import annotations

import numpy as np

from lb_consensus.core.scenario import Scenario

__all__ = ['draw_links']


def draw_links(scenario: Scenario, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The directed links (sources, targets) open in one tick.

    ``list``: each E_max link independently with its probability. ``ring_random``: the
    bidirectional ring, plus ``extra_links`` random pairs (a, b), a != b, both directions.
    """
    n = scenario.n
    src, dst, prob = scenario.links.edge_arrays(n)
    keep = prob >= 1.0
    if not keep.all():
        keep = keep | (rng.random(len(prob)) < prob)
    src, dst = src[keep], dst[keep]
    k = scenario.links.extra_links if scenario.links.kind == 'ring_random' else 0
    if k:
        a = rng.integers(0, n, k)
        b = (a + rng.integers(1, n, k)) % n  # uniform over b != a
        src = np.concatenate([src, a, b])
        dst = np.concatenate([dst, b, a])
    return src.astype(np.int64), dst.astype(np.int64)
