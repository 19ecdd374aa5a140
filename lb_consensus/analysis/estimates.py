"""What a run shows of its environment: delays, links, noise, latency."""


from __future__ import annotations

import math
from typing import NotRequired, TypedDict

import numpy as np

from lb_consensus.core import protocol
from lb_consensus.analysis.run import Run

__all__ = ['DelayEstimate', 'EdgeFrequency', 'Estimates', 'Independence', 'LagCorrelation',
           'Latency', 'LinkDelays', 'LinkEstimate', 'NoiseEstimate', 'NominalNoise',
           'PairCorrelation', 'estimates']


# -- the results ----------------------------------------------------------------------------

class LinkDelays(TypedDict):
    """The delays agent ``target`` used for its neighbour ``source``."""

    source: int  # the neighbour measured (j)
    target: int  # the agent that measured it (i)
    samples: int  # LinkDelay messages of this link
    counts: list[int]  # per delay 0, 1, .. (ticks)
    p_k: list[float]  # counts / samples: the link's empirical p_k


class DelayEstimate(TypedDict):
    """The delays the agents used (LinkDelay) against the scenario's p_k.

    Without LinkDelay only ``samples`` (0), the nominal figures and ``p_k`` /
    ``observed_max`` None.
    """

    samples: int  # LinkDelay messages in the bag (0: none)
    negative: NotRequired[int]  # negative delays (counted as 0); with LinkDelay samples
    counts: NotRequired[list[int]]  # per delay 0, 1, .. (ticks), all links; with LinkDelay samples
    p_k: list[float] | None  # counts / samples, empirical p_k; None: no LinkDelay
    nominal: list[float]  # the scenario's p_k, k = 0..max_delay
    nominal_max: int  # the scenario's max_delay, ticks
    observed_max: int | None  # largest delay used, ticks; None: no LinkDelay
    mean: NotRequired[float]  # mean delay used, ticks; with LinkDelay samples
    nominal_mean: NotRequired[float]  # sum_k k p_k of the scenario, ticks; with LinkDelay samples
    per_link: list[LinkDelays]  # per (source, target) link with samples (empty without LinkDelay)


class EdgeFrequency(TypedDict):
    """How often a link of E_max was open against its probability."""

    source: int  # sending agent j of link j -> i
    target: int  # receiving agent i
    nominal: float  # the scenario's probability that the link is open in a tick
    frequency: float  # fraction of the observed ticks it was open
    z: float  # (frequency - nominal) / sd; inf for a fixed link missed


class PairCorrelation(TypedDict):
    """Two random links: how correlated their open ticks are."""

    links: list[list[int]]  # [[source, target], [source, target]]
    correlation: float  # correlation of their open indicators over the observed ticks


class LagCorrelation(TypedDict):
    """One random link: open in a tick against open in the one before."""

    link: list[int]  # [source, target]
    lag1_autocorrelation: float  # correlation of its open indicator with the tick before


class Independence(TypedDict):
    """A2b: the random links independent (pairwise and over time) within 3 / sqrt(N)."""

    pairs: list[PairCorrelation]  # the first 50 pairs of random links
    lag1: list[LagCorrelation]  # the first 50 random links
    bound_3_over_sqrt_N: float  # 3 / sqrt(N), N the ticks observed
    holds: bool  # every |correlation| in pairs and lag1 (all of them) <= the bound
    random_links: int  # E_max links with 0 < nominal < 1


class LinkEstimate(TypedDict):
    """The link frequencies from TopologyUpdate (without any: only the first three keys)."""

    ticks_observed: int  # ticks with a TopologyUpdate in the bag (N)
    kind: str  # the scenario's links.kind
    edges: list[EdgeFrequency]  # per E_max link (empty without TopologyUpdate)
    links_outside_E_max: NotRequired[int]  # open links not in E_max ('list' kind, else 0); N > 0
    max_abs_z: NotRequired[float]  # max |z| over the edges; with N > 0
    independence: NotRequired[Independence]  # A2b; with N > 0
    extra_pair_frequency: NotRequired[float | None]  # ring_random only: observed per pair and tick
    extra_pair_nominal: NotRequired[float]  # ring_random only: the scenario's pair probability


class NominalNoise(TypedDict):
    """The scenario's measurement noise."""

    kind: str  # the scenario's measurement.noise
    sigma_own: float  # the scenario's sigma of an agent's own measurement
    sigma_neighbor: float  # the scenario's sigma of a neighbour's measurement


class NoiseEstimate(TypedDict):
    """The measurement noise from the control residuals (see :func:`_noise_estimate`).

    Not identifiable: ``identifiable`` False, the nominal noise, a note (and ``samples``
    when there were too few).
    """

    identifiable: bool  # False: no LinkDelay or fewer than 3 samples
    nominal: NominalNoise  # the scenario's noise
    samples: NotRequired[int]  # (agent, tick) residuals used; when LinkDelay is in the bag
    sigma: NotRequired[float]  # pooled sigma (own = neighbour); when identifiable
    sigma_neighbor: NotRequired[float | None]  # least squares; None: its variance came out < 0
    sigma_own: NotRequired[float | None]  # least squares; None: its variance came out < 0
    residual_mean_over_sd: NotRequired[float]  # mean of r / sd(r): the bias; when identifiable
    centred_z: NotRequired[float]  # that mean / its standard error (~N(0, 1)); when identifiable
    residual_rms: NotRequired[float]  # rms of the control residuals, work units; when identifiable
    note: str  # how it was estimated, or why not


class Latency(TypedDict):
    """Bag (recorder receive) time minus LoadStamped.header.stamp; only ``samples`` (0)
    without any."""

    samples: int  # LoadStamped with both stamps (0: none; then no other key)
    mean_ms: NotRequired[float]  # mean latency, ms
    median_ms: NotRequired[float]  # median latency, ms
    p95_ms: NotRequired[float]  # 95th percentile, ms
    p99_ms: NotRequired[float]  # 99th percentile, ms
    max_ms: NotRequired[float]  # largest latency, ms
    min_ms: NotRequired[float]  # smallest latency, ms
    tick_ms: NotRequired[float]  # the tick period, ms
    over_half_tick: NotRequired[float]  # fraction of the samples over half a tick
    per_agent_median_ms: NotRequired[list[float | None]]  # per agent (None: no sample)
    note: NotRequired[str]  # what is measured, in words
    values_ms: NotRequired[np.ndarray]  # (samples,) every latency, ms


class Estimates(TypedDict):
    """What the run shows of its environment."""

    delays: DelayEstimate  # p_k from LinkDelay
    links: LinkEstimate  # link frequencies from TopologyUpdate
    noise: NoiseEstimate  # sigma from the control residuals
    latency: Latency  # recorder receive time - LoadStamped stamp


# -- estimates ------------------------------------------------------------------------------

def estimates(run: Run) -> Estimates:
    """p_k per link and overall, link frequencies, noise level, network latency."""
    return {'delays': _delay_estimate(run), 'links': _link_estimate(run),
            'noise': _noise_estimate(run), 'latency': _latency(run)}


def _delay_estimate(run: Run) -> DelayEstimate:
    D = run.delays
    nominal = list(run.scenario.measurement.delay_probabilities)
    dmax = run.scenario.measurement.max_delay
    if not len(D['delay']):
        return {'samples': 0, 'nominal': nominal, 'nominal_max': dmax, 'p_k': None,
                'observed_max': None, 'per_link': []}
    d = D['delay']
    neg = int((d < 0).sum())
    d = np.maximum(d, 0)
    kmax = int(d.max())
    counts = np.bincount(d, minlength=max(kmax, dmax) + 1)
    per_link: list[LinkDelays] = []
    key = D['neighbor'] * run.n + D['agent']
    for k in np.unique(key).tolist():
        sel = key == k
        c = np.bincount(d[sel], minlength=len(counts))
        per_link.append({'source': int(k // run.n), 'target': int(k % run.n),
                         'samples': int(sel.sum()), 'counts': [int(v) for v in c],
                         'p_k': [float(v) for v in c / c.sum()]})
    return {'samples': int(d.size), 'negative': neg, 'counts': [int(v) for v in counts],
            'p_k': [float(v) for v in counts / counts.sum()], 'nominal': nominal,
            'nominal_max': dmax, 'observed_max': kmax, 'mean': float(d.mean()),
            'nominal_mean': float(np.dot(np.arange(len(nominal)), nominal)),
            'per_link': per_link}


def _link_estimate(run: Run) -> LinkEstimate:
    scen = run.scenario
    N = int(run.topo_present.sum())
    src, dst, prob = scen.links.edge_arrays(scen.n)
    out: LinkEstimate = {'ticks_observed': N, 'kind': scen.links.kind, 'edges': []}
    if N == 0:
        return out
    n = scen.n
    tick_ok = (run.topo_tick >= 0) & (run.topo_tick < run.ticks)
    key = run.topo_src[tick_ok] * n + run.topo_dst[tick_ok]
    tks = run.topo_tick[tick_ok]
    emax = {int(s) * n + int(d): e for e, (s, d) in enumerate(zip(src, dst))}
    in_emax = np.isin(key, np.fromiter(emax, dtype=np.int64, count=len(emax)))
    out['links_outside_E_max'] = int((~in_emax).sum()) if scen.links.kind == 'list' else 0
    # open matrix (ticks observed x E_max edges)
    obs_ticks = np.flatnonzero(run.topo_present)
    row_of = np.full(run.ticks, -1)
    row_of[obs_ticks] = np.arange(N)
    E = len(src)
    open_ = np.zeros((N, E), dtype=bool)
    ek = np.array([emax.get(int(k), -1) for k in key[in_emax].tolist()], dtype=np.int64) \
        if E <= 4096 else np.searchsorted(np.array(sorted(emax)), key[in_emax])
    if E > 4096:  # map sorted keys back to edge numbers
        order_keys = np.array(sorted(emax))
        edge_num = np.array([emax[int(k)] for k in order_keys])
        ek = edge_num[ek]
    open_[row_of[tks[in_emax]], ek] = True
    freq = open_.mean(axis=0)
    edges: list[EdgeFrequency] = []
    for e in range(E):
        p = float(prob[e])
        sd = math.sqrt(p * (1 - p) / N) if 0 < p < 1 else 0.0
        z = (freq[e] - p) / sd if sd > 0 else (0.0 if abs(freq[e] - p) < 1e-12 else math.inf)
        edges.append({'source': int(src[e]), 'target': int(dst[e]), 'nominal': p,
                      'frequency': float(freq[e]), 'z': float(z)})
    out['edges'] = edges
    out['max_abs_z'] = float(max((abs(e['z']) for e in edges), default=0.0))
    # A2b: independence of the random links (pairwise and over time)
    rnd = [e for e in range(E) if 0 < prob[e] < 1]
    pairs: list[PairCorrelation] = []
    for a in range(len(rnd)):
        for b in range(a + 1, len(rnd)):
            x, y = open_[:, rnd[a]].astype(float), open_[:, rnd[b]].astype(float)
            if x.std() > 0 and y.std() > 0:
                pairs.append({'links': [[int(src[rnd[a]]), int(dst[rnd[a]])],
                                        [int(src[rnd[b]]), int(dst[rnd[b]])]],
                              'correlation': float(np.corrcoef(x, y)[0, 1])})
    lag: list[LagCorrelation] = []
    for e in rnd:
        x = open_[:, e].astype(float)
        if N > 2 and x[1:].std() > 0 and x[:-1].std() > 0:
            lag.append({'link': [int(src[e]), int(dst[e])],
                        'lag1_autocorrelation': float(np.corrcoef(x[1:], x[:-1])[0, 1])})
    bound = 3.0 / math.sqrt(N) if N else math.inf
    out['independence'] = {
        'pairs': pairs[:50], 'lag1': lag[:50], 'bound_3_over_sqrt_N': bound,
        'holds': bool(all(abs(p['correlation']) <= bound for p in pairs)
                      and all(abs(v['lag1_autocorrelation']) <= bound for v in lag)),
        'random_links': len(rnd)}
    if scen.links.kind == 'ring_random':
        extra = int((~in_emax).sum())
        pairs_n = n * (n - 1) / 2
        out['extra_pair_frequency'] = float(extra / 2 / N / pairs_n) if N else None
        out['extra_pair_nominal'] = scen.links.extra_pair_probability(n)
    return out


def _noise_estimate(run: Run) -> NoiseEstimate:
    """sigma from control residuals: r = published - recomputed from true queues and delays.

    The LoadStamped of tick t carries the control of tick t - 1: u = alpha p_i sum_j b_ij
    ((q_j(t-1-d_j) + e_j) / p_j - (q_i(t-1) + e_i) / p_i). So r = alpha p_i (sum_j b_ij e_j
    / p_j - e_i sum_j b_ij / p_i), with Var r = s_nb^2 A + s_own^2 B, A = alpha^2 p_i^2
    sum_j b_ij^2 / p_j^2, B = alpha^2 (sum_j b_ij)^2: least squares for (s_nb^2, s_own^2)
    and the pooled sigma^2 = mean(r^2 / (A + B)) when both are equal (the scenarios' case).
    """
    meas = run.scenario.measurement
    nominal: NominalNoise = {'kind': meas.noise, 'sigma_own': meas.sigma_own,
               'sigma_neighbor': meas.sigma_neighbor}
    D = run.delays
    if not len(D['delay']):
        return {'identifiable': False, 'nominal': nominal,
                'note': 'no LinkDelay in the bag: the noise is not identifiable; nominal given'}
    T, n = run.ticks, run.n
    q, p = run.loads['queue_length'], run.loads['productivity']
    ctrl, step = run.loads['control'], run.loads['step_size']
    t = D['tick']
    i, j, d = D['agent'], D['neighbor'], D['delay']
    ok = (t + 1 < T) & (t - d >= 0) & (i < n) & (j < n) & (j >= 0) & (i >= 0)
    t, i, j, d = t[ok], i[ok], j[ok], d[ok]
    qj = q[t - d, j]
    pj = p[t - d, j]
    qi = q[t, i]
    pi = p[t, i]
    b = protocol.edge_weights(run.scenario.protocol.weights, pj, pi)
    term = b * (qj / pj - qi / pi)
    b2 = b * b / (pj * pj)
    # group by (agent, tick)
    g = t * n + i
    order = np.argsort(g, kind='stable')
    gs = g[order]
    uniq, start = np.unique(gs, return_index=True)
    sum_term = np.add.reduceat(term[order], start)
    sum_b = np.add.reduceat(b[order], start)
    sum_b2 = np.add.reduceat(b2[order], start)
    gt, gi = uniq // n, uniq % n
    alpha = step[gt + 1, gi]
    pp = p[gt, gi]
    recomputed = alpha * pp * sum_term
    published = ctrl[gt + 1, gi]
    r = published - recomputed
    A = alpha ** 2 * pp ** 2 * sum_b2
    B = alpha ** 2 * sum_b ** 2
    good = np.isfinite(r) & np.isfinite(A) & np.isfinite(B) & (A + B > 0)
    # in the fluid mode an agent's control is 0 when its queue clip... (kept as published)
    r, A, B = r[good], A[good], B[good]
    if r.size < 3:
        return {'identifiable': False, 'nominal': nominal, 'samples': int(r.size),
                'note': 'too few (agent, tick) samples with both queues in the bag'}
    pooled = float(np.mean(r * r / (A + B)))
    M = np.stack([A, B], axis=1)
    try:
        sol, *_ = np.linalg.lstsq(M, r * r, rcond=None)
        s_nb2, s_own2 = float(sol[0]), float(sol[1])
    except np.linalg.LinAlgError:
        s_nb2 = s_own2 = float('nan')
    z = r / np.sqrt(A + B)
    mean_z = float(z.mean())
    return {
        'identifiable': True, 'nominal': nominal, 'samples': int(r.size),
        'sigma': math.sqrt(max(pooled, 0.0)),
        'sigma_neighbor': math.sqrt(s_nb2) if s_nb2 >= 0 else None,
        'sigma_own': math.sqrt(s_own2) if s_own2 >= 0 else None,
        'residual_mean_over_sd': mean_z,
        'centred_z': float(mean_z * math.sqrt(r.size) / max(float(z.std()), 1e-300)),
        'residual_rms': float(np.sqrt(np.mean(r * r))),
        'note': ('from the residual of LoadStamped.control against the control recomputed '
                 'from the true queues, the delays of LinkDelay and the weights'),
    }


def _latency(run: Run) -> Latency:
    ok = run.present & (run.stamp_ns > 0) & (run.recv_ns > 0)
    if not ok.any():
        return {'samples': 0}
    ms = (run.recv_ns[ok] - run.stamp_ns[ok]) / 1e6
    per = [float(np.median((run.recv_ns[ok[:, i], i] - run.stamp_ns[ok[:, i], i]) / 1e6))
           if ok[:, i].any() else None for i in range(run.n)]
    tick_ms = run.tick_period * 1e3
    return {'samples': int(ms.size), 'mean_ms': float(ms.mean()),
            'median_ms': float(np.median(ms)), 'p95_ms': float(np.percentile(ms, 95)),
            'p99_ms': float(np.percentile(ms, 99)), 'max_ms': float(ms.max()),
            'min_ms': float(ms.min()), 'tick_ms': tick_ms,
            'over_half_tick': float((ms > tick_ms / 2).mean()),
            'per_agent_median_ms': per,
            'note': 'bag (recorder receive) time minus LoadStamped.header.stamp',
            'values_ms': ms}
