"""The stochastic discrete simulator: the local voting protocol run tick by tick.

One tick ``t`` (the same order in both modes):

1. draw the random network and measurements: which links of E_max are open (each with its
   probability; for ``ring_random`` the ring plus ``extra_links`` random pairs, both
   directions), a delay ``d ~ p_k`` per open link, and noise on the queue measurements;
2. measure: agent i's own load ``y_own = (q_i(t) + w_ii) / p_i`` and, per open link j -> i,
   ``y_nb = (q_j(t - d) + w_ij) / p_j`` (noise is on queue lengths; before t = 0 the history
   is ``q(0)``);
3. redistribute: ``paper`` mode (the fluid equations Nat_12) changes each queue by
   ``p_i u_i`` with ``u = protocol.local_voting_all(...)``; queues are then clipped at 0 and
   the work clipped is counted. ``jobs`` mode turns each open link's term into a flow of work
   (``protocol.link_flows``) and moves whole jobs from the tail of the giving queue;
4. serve: each agent serves ``min(q_i, p_i)`` (the paper's ``-1`` in load units; serving
   never exceeds the queue);
5. arrivals of tick ``t + 1`` join the queues, giving ``q(t + 1)``.

So ``q(t)`` holds every job that arrived at ticks ``<= t`` (``q(0)`` includes the jobs that
arrive at tick 0, e.g. ``arrivals.kind: initial``), and Nat_11's ``z_t`` is our arrivals of
tick ``t + 1``.

Monte Carlo replicas share one arrival realisation (stream 1 of ``scenario.rng``) and differ
in the protocol's randomness (stream 0): links, delays and noise, which is what the averaged
model averages over. The same seed gives bit-identical results.

Metrics, per tick and replica. The balanced load of the network is
``xbar(t) = sum_i q_i(t) / sum_i p_i`` (the consensus value x* of the averaged model without
service; with service and arrivals it is the load every agent would have if the present work
were balanced, which is what the protocol chases). Then

- ``err(t) = sqrt(mean_i (x_i(t) - xbar(t))^2)`` (the paper's Err with ``x* = xbar(t)``),
- ``max_dev(t) = max_i |x_i(t) - xbar(t)|`` (the paper's |D(t)|),
- ``queued_work``, ``jobs_in_queue`` (jobs mode), cumulative ``arrived``, ``served``,
  ``created`` (fluid: ``sum_i p_i u_i``, the work the asymmetric weights ``b = p_j / p_i``
  create or destroy) and ``clipped`` (fluid: work added by clipping queues at 0);
  ``total_work = queued + served - arrived`` equals the initial work plus ``created`` plus
  ``clipped`` (fluid) or the initial work exactly (jobs).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
import json
from pathlib import Path
import sys
import time
from typing import Any, Literal, TYPE_CHECKING, TypedDict

import numpy as np
import numpy.typing as npt

from lb_consensus.core import protocol
from lb_consensus.core.scenario import (Mode, MODES, NOISE_SAMPLING, NoiseSampling, Scenario,
                                        ScenarioError)
from lb_consensus.core.workload import generate_jobs, initial_jobs, Jobs

if TYPE_CHECKING:
    from lb_consensus.core.ensemble import SimBands
    from lb_consensus.core.jobs import JobQueues

__all__ = [
    'SimResult', 'reference_fluid', 'simulate', 'NOISE_SAMPLING', 'NoiseSampling',
    'SimSummary', 'SimExtra', 'Sojourn', 'SimTheory', 'TheoryFit', 'BandsSummary',
]

PROTOCOL_STREAM = 0  # stream of links, delays and noise
# NOISE_SAMPLING: 'auto', 'link', 'agent' (the NoiseSampling Literal, in core.scenario)


# -- random draws: exact categorical variables from random bits -----------------------------

def _categorical(rng: np.random.Generator, cum: np.ndarray, size: int) -> np.ndarray:
    """Draw ``d = #{k : U >= cum[k]}`` for U uniform on [0, 1), one per element, exactly.

    ``cum`` has shape (K, 1) (the same thresholds for every element) or (K, size). When
    every threshold is 0, 1/2 or 1, one random bit per element decides (the configs' delays
    0/1 with probability 1/2); otherwise a random byte gives U's first 8 bits and only the
    elements whose byte ties a threshold (about 1 in 256) draw the rest of U.
    """
    cum = np.asarray(cum, dtype=float)
    d = np.zeros(size, dtype=np.uint8)
    if size == 0 or cum.shape[0] == 0:
        return d
    if np.all((cum == 0.0) | (cum == 0.5) | (cum == 1.0)):
        half = _random_bits(rng, size)  # 1 iff U >= 1/2
        for c in cum:
            if c.size == 1:
                if c[0] == 0.5:
                    d += half
                elif c[0] <= 0.0:
                    d += np.uint8(1)
            else:
                d += np.where(c <= 0.0, 1, np.where(c >= 1.0, 0, half)).astype(np.uint8)
        return d
    byte = np.frombuffer(rng.bytes(size), dtype=np.uint8)
    scaled = cum * 256.0
    floor = np.floor(scaled)
    tie = np.zeros(size, dtype=bool)
    # U >= c  <=>  byte + rest >= 256 c: sure when byte > floor(256 c), impossible when
    # byte < floor(256 c), and on a tie it depends on the rest (unless 256 c is whole)
    for s, f in zip(scaled, floor):
        if f.size == 1:
            whole, fi = bool(s[0] == f[0]), int(f[0])
            d += byte > fi
            if whole:
                d += byte == fi
            else:
                tie |= byte == fi
        else:
            fi = f.astype(np.int16)
            eq = byte == fi
            d += byte > fi
            d += eq & (s == f)
            tie |= eq & (s != f)
    where = np.flatnonzero(tie)
    if len(where):
        u = (byte[where] + rng.random(len(where))) / 256.0
        c = cum if cum.shape[1] == 1 else cum[:, where]
        d[where] = (u[None, :] >= c).sum(axis=0)
    return d


def _random_bits(rng: np.random.Generator, size: int) -> np.ndarray:
    """``size`` fair random bits (uint8 0/1)."""
    return np.unpackbits(np.frombuffer(rng.bytes((size + 7) // 8), dtype=np.uint8),
                         count=size)


def _small_ints(rng: np.random.Generator, k: int, size: int) -> np.ndarray:
    """``size`` integers uniform on [0, k), k <= 2^16, as uint16, exactly.

    Lemire's multiply-shift on 16-bit words of the bit generator's raw output: x k >> 16
    with the words whose low half falls below 2^16 mod k redrawn (fewer than k / 2^16 of
    them), which makes every value equally likely. About 4x ``rng.integers`` here.
    """
    def words(m: int) -> np.ndarray:
        return rng.bit_generator.random_raw((m + 3) // 4).view(np.uint16)[:m]

    m = words(size).astype(np.uint32)
    m *= np.uint32(k)
    out = (m >> 16).astype(np.uint16)
    thresh = (1 << 16) % k
    if thresh:
        bad = np.flatnonzero((m & np.uint32(0xFFFF)) < thresh)
        while len(bad):
            m2 = words(len(bad)).astype(np.uint32) * np.uint32(k)
            ok = (m2 & np.uint32(0xFFFF)) >= thresh
            out[bad[ok]] = m2[ok] >> 16
            bad = bad[~ok]
    return out


def _standard_normal(rng: np.random.Generator, size: int) -> np.ndarray:
    """``size`` standard normals (float64) by Box-Muller, about 3x numpy's ziggurat here.

    The radius ``sqrt(-2 log U)`` uses a float64 U (tail to ~8.5 sigma), the angle a
    float32 uniform and float32 cos/sin (relative error ~1e-7, far below any use here).
    """
    h = (size + 1) // 2
    r = rng.random(h)
    np.subtract(1.0, r, out=r)  # (0, 1]
    np.log(r, out=r)
    r *= -2.0
    np.sqrt(r, out=r)
    th = rng.random(h, dtype=np.float32)
    th *= np.float32(2.0 * np.pi)
    z = np.empty(2 * h)
    np.cos(th, out=z[:h], casting='unsafe')
    np.sin(th, out=z[h:], casting='unsafe')
    z[:h] *= r
    z[h:] *= r
    return z[:size]


# -- the network over R replicas: precomputed link arrays and per-tick draws ---------------

@dataclass
class _Draws:
    """One tick's random draws for all replicas (flat agent index ``r * n + i``).

    The random extra links are M = R * K pairs (a, b), each bidirectional: link group
    ``ba`` (b -> a, a hears b) and group ``ab`` (a -> b); per-link arrays of the extra links
    are (2M,): the first M entries for ``ba``, the next M for ``ab``.
    """

    open_fixed: np.ndarray | None  # (R*Ef,) bool, None: all fixed links open
    pair_a: np.ndarray | None  # (M,) flat agent a of each random pair
    pair_b: np.ndarray | None
    delay_fixed: np.ndarray | None  # (R*Ef,) uint8, None: no delays
    delay_extra: np.ndarray | None  # (2M,)
    noise_own: np.ndarray | float  # (N,) own-queue noise (work units), 'link' sampling
    noise_fixed: np.ndarray | float  # (R*Ef,) neighbour-queue noise per link
    noise_extra: np.ndarray | float  # (2M,)
    noise_agent: np.ndarray | None  # (N,) standard normals, 'agent' sampling
    pair_ab: np.ndarray | None = None  # (3M,) [pair_a..., pair_b..., pair_a...] (base)


@dataclass
class _Group:
    """Directed links j -> i of one kind this tick, with everything the protocol needs."""

    src: np.ndarray  # flat source j per link
    dst: np.ndarray  # flat target i per link
    b: np.ndarray  # weight b^{ij}
    invp_src: np.ndarray  # 1 / p_j
    delay: np.ndarray | None  # uint8 delay per link
    noise: np.ndarray | float  # neighbour-queue noise per link (work units)
    open: np.ndarray | None  # bool per link, None: all open


class _Network:
    """Link arrays of E_max for R replicas and the per-tick draws of the random network."""

    def __init__(self, scenario: Scenario, replicas: int, *,
                 noise_sampling: NoiseSampling) -> None:
        n = scenario.n
        self.n, self.R, self.N = n, replicas, n * replicas
        self.rule = scenario.protocol.weights
        links, meas = scenario.links, scenario.measurement
        src, dst, prob = links.edge_arrays(n)
        # fixed links in slot order: slot k holds each target's k-th in-link, by target;
        # when every agent has the same in-degree S the per-agent sum over the fixed links
        # is a (S, n) reshape and a sum instead of a scatter (the ring: S = 2)
        slot = np.zeros(len(dst), dtype=np.int64)
        if len(dst):
            by_dst = np.argsort(dst, kind='stable')
            first = np.searchsorted(dst[by_dst], dst[by_dst], side='left')
            slot[by_dst] = np.arange(len(dst)) - first
        order = np.lexsort((dst, slot))
        src, dst, prob = src[order], dst[order], prob[order]
        self.src, self.dst, self.prob = src, dst, prob
        deg = np.bincount(dst, minlength=n)
        self.slots = int(deg[0]) if len(dst) and np.all(deg == deg[0]) else 0
        self.offs = (np.arange(replicas, dtype=np.int64) * n)[:, None]
        self.src_fixed = (self.offs + src[None, :]).ravel()
        self.dst_fixed = (self.offs + dst[None, :]).ravel()
        self.Ef = len(src)
        self.all_open = bool(np.all(prob >= 1.0))
        self.open_cum = np.tile(prob, replicas)[None, :]
        self.K = links.extra_links if links.kind == 'ring_random' else 0
        # delays: thresholds cum_k = p_0 + ... + p_{k-1}, k = 1..dmax, per-link overrides
        self.D = meas.max_delay + 1
        base = np.cumsum(meas.delay_probabilities)[:-1]
        self.delay_cum_extra = base[:, None]
        self.delay_cum_fixed = base[:, None]
        if meas.link_delay_probabilities:
            per = np.repeat(base[:, None], self.Ef, axis=1)
            index = {(int(s), int(t)): e for e, (s, t) in enumerate(zip(src, dst))}
            for s, t, ps in meas.link_delay_probabilities:
                if (s, t) not in index:
                    raise ScenarioError(
                        f'measurement.link_delays: link {s}->{t} is not a fixed link of '
                        'links (per-link delays apply to the listed links or the ring)')
                per[:, index[(s, t)]] = np.cumsum(ps)[:-1]
            self.delay_cum_fixed = np.tile(per, (1, replicas))
        self.delay_half = bool(self.D == 2 and self.delay_cum_fixed.shape == (1, 1)
                               and self.delay_cum_fixed[0, 0] == 0.5
                               and self.delay_cum_extra[0, 0] == 0.5)
        self.noise_kind = meas.noise
        self.sigma_own, self.sigma_nb = meas.sigma_own, meas.sigma_neighbor
        noisy = meas.noise != 'none' and (self.sigma_own > 0 or self.sigma_nb > 0)
        if noise_sampling not in NOISE_SAMPLING:
            raise ValueError(f'noise_sampling: {noise_sampling!r} is not allowed; expected '
                             f'one of {", ".join(NOISE_SAMPLING)}')
        if noise_sampling == 'agent' and noisy and meas.noise != 'normal':
            raise ValueError("noise_sampling='agent' needs normal noise (a sum of normals is "
                             f'normal); the scenario has {meas.noise!r}')
        self.noisy = noisy
        self.aggregate = noisy and noise_sampling in ('agent', 'auto') and \
            meas.noise == 'normal'
        # the fast control needs no per-link noise: none, or normal noise drawn per agent
        self.fast = noise_sampling != 'link' and (not noisy or self.aggregate)
        self.set_productivity(np.asarray(scenario.agents.productivity, dtype=float))

    def set_productivity(self, p: np.ndarray) -> None:
        """Recompute everything that depends on p (once, or per tick for a p profile)."""
        self.p = p
        self.p_flat = np.tile(p, self.R)
        self.invp = 1.0 / p
        self.invp_flat = np.tile(self.invp, self.R)
        b = protocol.edge_weights(self.rule, p[self.src], p[self.dst])
        self.b_fixed = np.tile(b, self.R)
        self.invp_src_fixed = np.tile(self.invp[self.src], self.R)
        self.c_fixed = self.b_fixed * self.invp_src_fixed
        # (np.ndarray: numpy's stub types a weighted bincount as integers; it is float64)
        self.s1_fixed: np.ndarray = np.bincount(self.dst_fixed, weights=self.b_fixed,
                                                minlength=self.N)
        self.s2_fixed: np.ndarray = np.bincount(self.dst_fixed, weights=self.c_fixed ** 2,
                                                minlength=self.N)

    def draw(self, rng: np.random.Generator) -> _Draws:
        """One tick's draws, always in the same order (so the same seed, the same run)."""
        R, K, N = self.R, self.K, self.N
        open_fixed = None
        if not self.all_open:
            open_fixed = _categorical(rng, self.open_cum, R * self.Ef) == 0
        ab: np.ndarray | None = None
        pair_a: np.ndarray | None = None
        pair_b: np.ndarray | None = None
        if K:
            ab = self._draw_pairs(rng)  # [a..., b..., a...]: [:2M] targets, [M:] sources
            pair_a, pair_b = ab[:R * K], ab[R * K:2 * R * K]
        delay_f: np.ndarray | None = None
        delay_x: np.ndarray | None = None
        if self.D > 1 and self.delay_half:  # delays 0/1 with probability 1/2: one bit each
            bits = _random_bits(rng, R * self.Ef + 2 * R * K)
            delay_f = bits[:R * self.Ef]
            if K:
                delay_x = bits[R * self.Ef:]
        elif self.D > 1:
            delay_f = _categorical(rng, self.delay_cum_fixed, R * self.Ef)
            if K:
                delay_x = _categorical(rng, self.delay_cum_extra, 2 * R * K)
        noise_own: np.ndarray | float = 0.0
        noise_f: np.ndarray | float = 0.0
        noise_x: np.ndarray | float = 0.0
        noise_agent = None
        if self.noisy and self.aggregate:
            noise_agent = _standard_normal(rng, N)
        elif self.noisy:
            noise_own = protocol.noise(rng, self.noise_kind, self.sigma_own, N)
            noise_f = protocol.noise(rng, self.noise_kind, self.sigma_nb, R * self.Ef)
            if K:
                noise_x = protocol.noise(rng, self.noise_kind, self.sigma_nb, 2 * R * K)
        return _Draws(open_fixed, pair_a, pair_b, delay_f, delay_x, noise_own, noise_f,
                      noise_x, noise_agent, ab)

    def _draw_pairs(self, rng: np.random.Generator) -> np.ndarray:
        """The R * K random pairs (a, b) of a tick, flat agent indices [a..., b..., a...].

        One draw per pair: a uniform, b uniform among the other n - 1 agents, so (a, b) is
        uniform over ordered pairs of distinct agents.
        """
        R, K, n = self.R, self.K, self.n
        ab = np.empty((3, R, K), dtype=np.int64)  # rows a, b, a
        a, b = ab[0], ab[1]
        if n <= 1 << 15:  # 16-bit draws; a + offset < 2^16 and wraps below n
            a16 = _small_ints(rng, n, R * K).reshape(R, K)
            b16 = _small_ints(rng, n - 1, R * K).reshape(R, K)
            b16 += np.uint16(1)
            b16 += a16
            np.minimum(b16, b16 - np.uint16(n), out=b16)  # b - n wraps above b if b < n
            np.add(a16, self.offs, out=a)
            np.add(b16, self.offs, out=b)
        else:
            a[...] = rng.integers(0, n, (R, K))
            np.add(a, rng.integers(1, n, (R, K)), out=b)
            b -= n * (b >= n)
            a += self.offs
            b += self.offs
        ab[2] = a
        return ab.reshape(-1)

    def _fixed(self, delay: np.ndarray | None, open_mask: np.ndarray | None,
               noise: np.ndarray | float) -> _Group:
        return _Group(self.src_fixed, self.dst_fixed, self.b_fixed, self.invp_src_fixed,
                      delay, noise, open_mask)

    def groups(self, draws: _Draws) -> list[_Group]:
        """This tick's link groups: the fixed links, then the extra links b -> a, a -> b."""
        out = [self._fixed(draws.delay_fixed, draws.open_fixed, draws.noise_fixed)]
        a, b = draws.pair_a, draws.pair_b
        if a is not None and b is not None:
            m = len(a)
            pa, pb = self.p_flat[a], self.p_flat[b]
            ia, ib = self.invp_flat[a], self.invp_flat[b]
            dx, nx = draws.delay_extra, draws.noise_extra
            d1 = d2 = None
            if dx is not None:
                d1, d2 = dx[:m], dx[m:]
            n1 = n2 = nx
            if isinstance(nx, np.ndarray):
                n1, n2 = nx[:m], nx[m:]
            out.append(_Group(b, a, protocol.edge_weights(self.rule, pb, pa), ib, d1, n1,
                              None))
            out.append(_Group(a, b, protocol.edge_weights(self.rule, pa, pb), ia, d2, n2,
                              None))
        return out

    def measured(self, g: _Group, hist: np.ndarray, x_own: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(y_nb, y_own at the target) per link: q_j(t - d) and q_i(t) measured, in loads.

        ``hist[k]`` holds q(t - k) (flat over replicas); noise is on the queues.
        """
        q = self._delayed(hist, g.delay, g.src)
        if np.ndim(g.noise) or g.noise != 0.0:
            q += g.noise
        q *= g.invp_src
        return q, x_own[g.dst]

    def _delayed(self, hist: np.ndarray, delay: np.ndarray | None, src: np.ndarray
                 ) -> np.ndarray:
        """q_src(t - delay) per link (a new array): ``hist[k]`` holds q(t - k), flat."""
        if delay is None:
            return hist[0][src]
        index = np.multiply(delay, self.N, dtype=np.int64)
        index += src
        return hist.reshape(-1)[index]

    def control(self, draws: _Draws, hist: np.ndarray, x: np.ndarray,
                alpha: float) -> np.ndarray:
        """u for every agent of every replica (load units), flat (N,): eq. Nat_7."""
        if self.fast:
            return self._control_fast(draws, hist, x, alpha)
        N = self.N
        own = draws.noise_own
        x_own = x if np.ndim(own) == 0 and own == 0.0 else (hist[0] + own) * self.invp_flat
        u = np.zeros(N)
        for g in self.groups(draws):
            y_nb, y_own = self.measured(g, hist, x_own)
            u += protocol.local_voting_all(alpha, g.b, y_nb, y_own, g.dst, N, g.open)
        return u

    def _sum_fixed(self, w: np.ndarray) -> np.ndarray:
        """Per-agent sums over the fixed links of a per-link array (R * Ef,)."""
        if self.slots == 1:
            return w
        if self.slots:
            w3 = w.reshape(self.R, self.slots, self.n)
            out = np.add(w3[:, 0], w3[:, 1])
            for k in range(2, self.slots):
                out += w3[:, k]
            return out.reshape(-1)
        return np.bincount(self.dst_fixed, weights=w, minlength=self.N)

    def _control_fast(self, draws: _Draws, hist: np.ndarray, x: np.ndarray,
                      alpha: float) -> np.ndarray:
        """``control`` with the sum distributed: u_i = alpha (T_i - S1_i y_own_i) + noise.

        T_i = sum_e b_e y_nb_e and S1_i = sum_e b_e over i's open in-links; the same
        arithmetic as ``protocol.local_voting_all`` regrouped (equal up to rounding; tested),
        with fewer passes over the links. The noise part, sum_e b_e w_e / p_j - S1_i w_ii /
        p_i, is one centred normal per agent of variance sigma_nb^2 S2_i + sigma_own^2
        S1_i^2 / p_i^2 with S2_i = sum_e (b_e / p_j)^2: exact in law.

        The fixed links are summed per agent by a reshape when the in-degrees are equal
        (slot order, see ``__init__``); the extra links' two directions are one scatter
        per sum over the (2M,) targets ``[a..., b...]``.
        """
        noisy = draws.noise_agent is not None
        # fixed links
        qf = self._delayed(hist, draws.delay_fixed, self.src_fixed)
        open_f = draws.open_fixed
        s2: np.ndarray | None = None  # S2 (only with noise)
        if open_f is None:
            qf *= self.c_fixed
            total = self._sum_fixed(qf)
            s1 = self.s1_fixed.copy()
            if noisy:
                s2 = self.s2_fixed.copy()
        else:
            cf = self.c_fixed * open_f
            qf *= cf
            total = self._sum_fixed(qf)
            s1 = self._sum_fixed(self.b_fixed * open_f)
            if noisy:
                cf *= cf
                s2 = self._sum_fixed(cf)
        if draws.pair_ab is not None:
            self._add_extra_links(draws.pair_ab, draws.delay_extra, hist, total, s1, s2)
        x1 = s1 * x
        total -= x1
        if s2 is not None and draws.noise_agent is not None:
            s1 *= self.invp_flat
            s1 *= s1
            s1 *= self.sigma_own ** 2
            s2 *= self.sigma_nb ** 2
            s2 += s1
            np.sqrt(s2, out=s2)
            s2 *= draws.noise_agent
            total += s2
        total *= alpha
        return total

    def _add_extra_links(self, pair_ab: np.ndarray, delay: np.ndarray | None,
                         hist: np.ndarray, total: np.ndarray, s1: np.ndarray,
                         s2: np.ndarray | None) -> None:
        """Add the random extra links' terms to T, S1 (and S2, with noise), in place.

        Link e runs src2[e] -> dst2[e], dst2 = [a, b], src2 = [b, a]: both directions of
        the M pairs from the (3M,) ``pair_ab`` = [a..., b..., a...].
        """
        N = self.N
        M = len(pair_ab) // 3
        dst2, src2 = pair_ab[:2 * M], pair_ab[M:]
        psrc = self.p_flat[src2]
        if self.rule == 'harmonic':  # b = 2 p_j / (p_i + p_j), c = b / p_j symmetric
            c = psrc[:M] + psrc[M:]
            np.divide(2.0, c, out=c)
            cw = np.concatenate((c, c))
            bw = cw * psrc
        else:
            pdst = psrc.reshape(2, M)[::-1].reshape(-1)
            bw = protocol.edge_weights(self.rule, psrc, pdst)
            cw = bw / psrc
        qx = self._delayed(hist, delay, src2)
        qx *= cw
        total += np.bincount(dst2, weights=qx, minlength=N)
        s1 += np.bincount(dst2, weights=bw, minlength=N)
        if s2 is not None:
            cw *= cw
            s2 += np.bincount(dst2, weights=cw, minlength=N)


# -- results ------------------------------------------------------------------------------
#
# The summary's optional keys are in ``total=False`` classes rather than NotRequired[...]:
# with ``from __future__ import annotations`` Python 3.11 cannot see NotRequired in a string
# annotation, and the TypedDict's __optional_keys__ would be wrong at run time.

class Sojourn(TypedDict):
    """Sojourn times (completion - arrival, ticks) of the jobs completed, all replicas."""

    completed: int  # jobs completed, summed over the replicas
    mean: float  # mean sojourn time, ticks
    median: float  # median sojourn time, ticks
    p95: float  # 95th percentile of the sojourn times, ticks
    max: float  # longest sojourn time, ticks


class TheoryFit(TypedDict):
    """The run against the averaged model: mean square distance per tick, its max and end."""

    mse_max: float  # max over t of the replica mean ||x(t) - averaged(t)||^2 (loads^2)
    mse_final: float  # the same at the last tick
    mse_max_per_agent: float  # mse_max / n


class SimTheory(TheoryFit):
    """``TheoryFit`` with the arrays behind it (saved in sim.npz, not in the summary)."""

    mse: np.ndarray  # (T+1,) replica mean of ||x(t) - reference(t)||^2
    distance: np.ndarray  # (T+1, R) ||x(t) - reference(t)||^2 of each replica
    trajectory: np.ndarray  # (T+1, n) the averaged model's loads (the reference)


class SimExtra(TypedDict, total=False):
    """Mode-specific facts of a run (the summary's last keys)."""

    noise_sampling: Literal['link', 'agent']  # how the noise was drawn (jobs mode: always 'link')
    workers: int  # fluid, and jobs with replicas > 1: processes for the replica blocks
    replica_blocks: int  # the same: blocks of replicas (fluid: 16, one stream each; jobs: <= 50)
    arriving_jobs: int  # jobs mode: jobs that arrived in ticks 0..ticks
    initial_jobs: int  # jobs mode: jobs the initial queues were split into


class _SimSummaryRequired(TypedDict):
    """The keys every summary has."""

    scenario: str  # scenario name
    mode: Mode  # the mode that ran: 'paper' fluid Nat_12, 'jobs' whole jobs
    redistribution: bool  # False: the no-transfer baseline
    seed: int  # the scenario seed
    agents: int  # n, the number of agents
    ticks: int  # ticks simulated
    replicas: int  # Monte Carlo replicas
    jobs: int  # arriving jobs in ticks 0..ticks (jobs mode: plus the initial jobs)
    makespan: float | int | None  # one replica: its tick; several: the mean; None: unfinished
    makespan_finished_replicas: int  # replicas whose queues all emptied after the last arrival
    wall_s: float  # wall-clock time of the simulation, seconds
    agent_ticks_per_s: float | None  # agents * ticks * replicas / wall_s; None: wall_s was 0
    final_err: float  # Err(t) at the last tick, x* = sum q / sum p (load units)
    final_max_dev: float  # |D(t)| = max_i |x_i - xbar| at the last tick (load units)
    peak_max_dev: float  # max over ticks of the replica-mean |D(t)|
    mean_max_dev: float  # |D(t)| averaged over all ticks and replicas
    final_xbar: float  # xbar = sum q / sum p at the last tick
    initial_work: float  # work in the initial queues at tick 0, work units
    arrived_work: float  # work that arrived in ticks 0..ticks, work units
    served_work: float  # work served by the end, work units
    final_queued_work: float  # work still queued at the end, work units
    work_created: float  # fluid: sum of p_i u_i, work the protocol created (0 in jobs mode)
    work_clipped: float  # fluid: work added by clipping queues at 0 (0 in jobs mode)


class _BandsSummaryRequired(TypedDict):
    """The keys every bands summary has."""

    file: str  # the file that holds the band arrays ('sim.npz', beside summary.json)
    stats: list[str]  # axis 1 of every band array: mean, q01, q05, q95, q99 (over replicas)
    arrays: list[str]  # the band keys: band_loads (K, 5, n), band_err ... (T+1, 5), ...
    floor: float  # mean over the replicas of each one's mean Err^2 over the last floor_ticks
    floor_q05: float  # 5 % quantile over the replicas of that per-replica floor
    floor_q95: float  # 95 % quantile over the replicas of that per-replica floor
    floor_ticks: int  # the last ticks the floor averages over (50, or all if fewer)


class BandsSummary(_BandsSummaryRequired, total=False):
    """Where a run's ensemble bands are (``core.ensemble``) and its pooled Err^2 floor."""

    plot: str  # lb-sim: the PNG beside sim.npz (per agent mean and bands, and Err(t))


class SimSummary(_SimSummaryRequired, SimExtra, total=False):
    """``SimResult.summary()`` (summary.json, lb-sim --json): replica means at the end."""

    final_jobs_in_queue: float  # jobs mode: jobs queued at the end (replica mean)
    sojourn: Sojourn  # jobs mode, when some job completed
    theory: TheoryFit  # with the theory comparison (redistribution on)
    bands: BandsSummary  # with ensemble bands (lb-sim with --replicas > 1)


@dataclass
class SimResult:
    """A simulation's records, metrics and summary; ``save`` writes npz + summary.json."""

    scenario: Scenario
    mode: Mode
    redistribution: bool
    replicas: int
    ticks: int
    record_ticks: np.ndarray  # (K,) ticks recorded
    loads: np.ndarray  # (K, R, n) float32, x = q / p
    queues: np.ndarray  # (K, R, n) float32
    metrics: dict[str, np.ndarray]  # per tick: (T+1, R) arrays (theory_mse: (T+1,))
    makespan: np.ndarray  # (R,) first tick all queues are empty after all arrivals; -1: never
    jobs: int  # jobs that arrived within the run (jobs mode: initial-queue jobs included)
    wall_s: float
    sojourn: Sojourn | None = None
    theory: SimTheory | None = None
    extra: SimExtra = field(default_factory=SimExtra)
    # jobs mode, run in this process (workers 1): each block's engine (agent r * n + i and
    # job id ``id * B + r`` for its replica r of B); with workers, each block was check()ed
    engines: list[JobQueues] = field(default_factory=list, repr=False)
    bands: SimBands | None = field(default=None, repr=False)  # core.ensemble's bands

    @property
    def seed(self) -> int:
        return self.scenario.seed

    def summary(self) -> SimSummary:
        """The run in numbers (replica means where there are replicas)."""
        m = self.metrics
        fin = {k: float(np.mean(v[-1])) for k, v in m.items() if v.ndim == 2}
        done = self.makespan[self.makespan >= 0]
        makespan: float | int | None
        if len(done) < len(self.makespan):
            makespan = None
        elif self.replicas == 1:
            makespan = int(self.makespan[0])
        else:
            makespan = float(done.mean())
        out: SimSummary = {
            'scenario': self.scenario.name, 'mode': self.mode,
            'redistribution': self.redistribution, 'seed': self.seed,
            'agents': self.scenario.n, 'ticks': self.ticks, 'replicas': self.replicas,
            'jobs': self.jobs, 'makespan': makespan,
            'makespan_finished_replicas': int(len(done)),
            'wall_s': round(self.wall_s, 4),
            'agent_ticks_per_s': (self.scenario.n * self.ticks * self.replicas
                                  / self.wall_s if self.wall_s > 0 else None),
            'final_err': fin['err'], 'final_max_dev': fin['max_dev'],
            'peak_max_dev': float(np.max(np.mean(m['max_dev'], axis=1))),
            'mean_max_dev': float(np.mean(m['max_dev'])),
            'final_xbar': fin['xbar'],
            'initial_work': float(np.mean(m['total_work'][0])),
            'arrived_work': fin['arrived'], 'served_work': fin['served'],
            'final_queued_work': fin['queued_work'],
            'work_created': fin['created'], 'work_clipped': fin['clipped'],
        }
        if 'jobs_in_queue' in m:
            out['final_jobs_in_queue'] = fin['jobs_in_queue']
        if self.sojourn is not None:
            out['sojourn'] = self.sojourn
        if self.theory is not None:
            th = self.theory
            out['theory'] = {'mse_max': th['mse_max'], 'mse_final': th['mse_final'],
                             'mse_max_per_agent': th['mse_max_per_agent']}
        out.update(self.extra)
        if self.bands is not None:
            out['bands'] = self.bands.summary()
        return out

    def save(self, out_dir: str | Path, *,
             bands: Callable[[], SimBands] | None = None, compress: bool = False) -> Path:
        """Write ``sim.npz`` (record_ticks, loads, queues, metric_*, theory_*, band_*) and
        ``summary.json``.

        ``compress``: deflate the members (zlib level NPZ_LEVEL, as np.savez_compressed
        does); by default they are stored, as np.savez does (np.load reads both).

        ``bands``: a function giving the run's bands (``ensemble.ensemble_bands``), run in
        a thread while the other arrays are compressed (both mostly without the GIL); its
        answer becomes ``self.bands`` and is written last, as ``self.bands`` would be.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {'record_ticks': self.record_ticks,
                                         'loads': self.loads, 'queues': self.queues,
                                         'makespan': self.makespan}
        arrays.update({f'metric_{k}': v for k, v in self.metrics.items()})
        if self.theory is not None:
            arrays['theory_mse'] = self.theory['mse']
            arrays['theory_trajectory'] = self.theory['trajectory']
        with _NpzWriter(out / 'sim.npz', compress=compress) as npz:
            if bands is None:
                npz.write(arrays)
            else:
                from concurrent.futures import ThreadPoolExecutor

                with ThreadPoolExecutor(1) as pool:
                    later = pool.submit(bands)
                    npz.write(arrays)
                    self.bands = later.result()
            if self.bands is not None:
                npz.write(self.bands.arrays())
        (out / 'summary.json').write_text(json.dumps(self.summary(), indent=2) + '\n')
        return out


NPZ_LEVEL = 1  # zlib level of a compressed sim.npz: about 2x faster than numpy's (6)


class _NpzWriter:
    """``np.savez`` (or, ``compress``, ``np.savez_compressed`` at zlib level NPZ_LEVEL),
    member by member: the same members, read by np.load.

    (lb-sim on ring_1024, 64 replicas, 600 ticks, --record-every 10: 42 MB of arrays,
    mostly the float32 loads and queues; stored in 0.07 s; level 1 wrote 16.1 MB in 0.5 s,
    level 6 14.6 MB in 1.0-1.1 s: a third of the command's time after the simulation.)
    """

    def __init__(self, path: Path, *, compress: bool = False) -> None:
        import zipfile

        if compress:
            self.zip = zipfile.ZipFile(path, 'w', compression=zipfile.ZIP_DEFLATED,
                                       compresslevel=NPZ_LEVEL)
        else:
            self.zip = zipfile.ZipFile(path, 'w', compression=zipfile.ZIP_STORED)

    def write(self, arrays: dict[str, np.ndarray]) -> None:
        for key, value in arrays.items():
            with self.zip.open(f'{key}.npy', 'w', force_zip64=True) as f:  # as np.savez
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)

    def __enter__(self) -> _NpzWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.zip.close()


# -- progress on stderr -------------------------------------------------------------------

class _Progress:
    """A minimal progress bar on stderr (no dependency)."""

    def __init__(self, total: int, *, enabled: bool, label: str = 'sim') -> None:
        self.total, self.enabled, self.label = total, enabled, label
        self.start = time.perf_counter()
        self.last = -1.0

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.last < 0.2 and done < self.total:
            return
        self.last = now
        frac = done / max(self.total, 1)
        bar = '#' * int(30 * frac)
        eta = (now - self.start) * (1 - frac) / frac if frac > 0 else 0.0
        sys.stderr.write(f'\r{self.label} [{bar:<30}] {done}/{self.total} '
                         f'{now - self.start:6.1f}s eta {eta:5.1f}s')
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            self.update(self.total)
            sys.stderr.write('\n')
            sys.stderr.flush()


# -- the simulator ------------------------------------------------------------------------

def simulate(scenario: Scenario, *, mode: Mode | None = None, replicas: int = 1,
             ticks: int | None = None, redistribution: bool = True, record_every: int = 1,
             progress: bool = False, noise_sampling: NoiseSampling = 'auto',
             theory: bool = True, workers: int = 1,
             record_dtype: npt.DTypeLike = np.float32) -> SimResult:
    """Run the stochastic discrete system for ``ticks`` ticks and ``replicas`` replicas.

    ``mode``: ``'paper'`` (fluid, eq. Nat_12) or ``'jobs'`` (whole jobs, exact
    conservation); default the scenario's ``protocol.mode``. ``redistribution=False`` is the
    paper's baseline (no transfers). ``noise_sampling``: ``'link'`` draws one noise per
    measurement; ``'agent'`` (fluid mode, normal noise) draws the noise part of each u_i as
    one normal of the right variance, exact in law and much faster; ``'auto'`` picks
    ``'agent'`` when it applies. ``theory``: compare with ``theory.averaged_trajectory``
    when that module exists (paper mode with redistribution). ``workers``: processes for
    the replica blocks (fluid: blocks of 16 replicas, each with its own random stream;
    jobs: blocks of up to ``JOBS_BLOCK`` replicas, each replica with its own stream), so the
    result does not depend on ``workers``. ``record_dtype``: of the recorded
    loads and queues (float32 halves the memory; metrics are always float64).
    """
    mode = scenario.protocol.mode if mode is None else mode
    if mode not in MODES:
        raise ScenarioError(f'mode: {mode!r} is not allowed; expected one of '
                            f'{", ".join(MODES)}')
    if mode != scenario.protocol.mode:  # so the theory models the mode that runs
        scenario = scenario.with_changes(protocol=replace(scenario.protocol, mode=mode))
    ticks = scenario.ticks if ticks is None else int(ticks)
    if ticks < 1:
        raise ScenarioError(f'ticks: {ticks!r} is not allowed; expected an integer >= 1')
    if replicas < 1:
        raise ScenarioError(f'replicas: {replicas!r} is not allowed; expected an integer '
                            '>= 1')
    if record_every < 1:
        raise ScenarioError(f'record_every: {record_every!r} is not allowed; expected an '
                            'integer >= 1')
    if mode == 'jobs':
        if noise_sampling == 'agent':
            raise ValueError("noise_sampling='agent' applies to the fluid mode only (jobs "
                             'mode needs one measurement per link)')
        return _simulate_jobs(scenario, replicas=replicas, ticks=ticks,
                              redistribution=redistribution, record_every=record_every,
                              progress=progress, theory=theory, workers=max(1, int(workers)),
                              record_dtype=record_dtype)
    return _simulate_fluid(scenario, replicas=replicas, ticks=ticks,
                           redistribution=redistribution, record_every=record_every,
                           progress=progress, noise_sampling=noise_sampling,
                           theory=theory, workers=max(1, int(workers)),
                           record_dtype=record_dtype)


def _record_ticks(ticks: int, every: int) -> np.ndarray:
    rec = np.arange(0, ticks + 1, every)
    return rec if rec[-1] == ticks else np.append(rec, ticks)


class _Metrics:
    """Per-tick metrics for R replicas (arrays (T+1, R))."""

    NAMES = ('err', 'max_dev', 'xbar', 'queued_work', 'arrived', 'served', 'created',
             'clipped', 'total_work')

    def __init__(self, ticks: int, R: int, *, extra: tuple[str, ...] = ()) -> None:
        self.a: dict[str, np.ndarray] = {k: np.zeros((ticks + 1, R))
                                         for k in self.NAMES + extra}

    def record(self, t: int, q: np.ndarray, psum: float, x: np.ndarray,
               arrived: np.ndarray, served: np.ndarray, created: np.ndarray,
               clipped: np.ndarray) -> None:
        """Metrics of tick t from q and x (R, n); xbar = sum q / sum p per replica."""
        a = self.a
        n = x.shape[1]
        qs = q.sum(axis=1)
        xbar = qs / psum
        # mean (x - c)^2 = mean x^2 - 2 c mean x + c^2 (one pass fewer; x ~ c is harmless
        # in float64 at these magnitudes); max |x - c| from the row max and min
        sq = np.einsum('ij,ij->i', x, x) / n
        mean = x.sum(axis=1) / n
        a['err'][t] = np.sqrt(np.maximum(sq - 2.0 * xbar * mean + xbar * xbar, 0.0))
        a['max_dev'][t] = np.maximum(x.max(axis=1) - xbar, xbar - x.min(axis=1))
        a['xbar'][t] = xbar
        a['queued_work'][t] = qs
        a['arrived'][t] = arrived
        a['served'][t] = served
        a['created'][t] = created
        a['clipped'][t] = clipped
        a['total_work'][t] = qs + served - arrived


def _theory_reference(scenario: Scenario, ticks: int) -> np.ndarray:
    """The averaged model's loads (ticks+1, n)."""
    from lb_consensus.core.theory import averaged_trajectory

    return np.asarray(averaged_trajectory(scenario, ticks, kind='discrete'), dtype=float)


BLOCK = 16  # fluid replicas per block: each block has its own random stream


def _blocks(replicas: int) -> list[int]:
    """Replicas per block: blocks of BLOCK, the last one smaller."""
    full, rest = divmod(replicas, BLOCK)
    return [BLOCK] * full + ([rest] if rest else [])


def _block_rng(scenario: Scenario, block: int) -> np.random.Generator:
    """The protocol's generator of replica block ``block`` (children of stream 0)."""
    return scenario.rng(PROTOCOL_STREAM).spawn(block + 1)[block]


_JOBS_CACHE: dict[tuple[str, int, int, str], Jobs] = {}


def _shared_jobs(scenario: Scenario) -> Jobs:
    """generate_jobs, computed once per run and inherited by forked block workers."""
    key = (scenario.name, scenario.seed, scenario.n, repr(scenario.arrivals))
    jobs = _JOBS_CACHE.get(key)
    if jobs is None:
        jobs = generate_jobs(scenario)
        _JOBS_CACHE.clear()
        _JOBS_CACHE[key] = jobs
    return jobs


class _FluidTask(TypedDict):
    """The arguments of one replica block (``_fluid_block``), as sent to a worker."""

    scenario: Scenario
    block: int
    replicas: int
    ticks: int
    redistribution: bool
    record_every: int
    noise_sampling: NoiseSampling
    ref: np.ndarray | None
    record_dtype: npt.DTypeLike


class _FluidPart(TypedDict):
    """What one replica block returns (its replicas along axis 1 / 0 of the arrays)."""

    metrics: dict[str, np.ndarray]
    loads: np.ndarray
    queues: np.ndarray
    makespan: np.ndarray
    mse_sum: np.ndarray  # (T+1,) sum over the block of ||x - ref||^2 (0 without ref)
    distance: np.ndarray  # (T+1, R) ||x - ref||^2 per replica (0 without ref)
    record_ticks: np.ndarray
    jobs: int
    noise_sampling: Literal['link', 'agent']


def _theory_fit(ref: np.ndarray, mse: np.ndarray, n: int, distance: np.ndarray
                ) -> SimTheory:
    """The comparison with the averaged model from the replica-mean square distance."""
    return {'mse': mse, 'trajectory': ref, 'distance': distance,
            'mse_max': float(mse.max()), 'mse_final': float(mse[-1]),
            'mse_max_per_agent': float(mse.max() / n)}


def _simulate_fluid(scenario: Scenario, *, replicas: int, ticks: int, redistribution: bool,
                    record_every: int, progress: bool, noise_sampling: NoiseSampling,
                    theory: bool, workers: int, record_dtype: npt.DTypeLike) -> SimResult:
    start = time.perf_counter()
    _JOBS_CACHE.clear()
    _shared_jobs(scenario)
    ref = _theory_reference(scenario, ticks) if theory and redistribution else None
    sizes = _blocks(replicas)
    tasks = [_FluidTask(scenario=scenario, block=b, replicas=r, ticks=ticks,
                        redistribution=redistribution, record_every=record_every,
                        noise_sampling=noise_sampling, ref=ref, record_dtype=record_dtype)
             for b, r in enumerate(sizes)]
    bar = _Progress(ticks * len(tasks), enabled=progress, label=f'{scenario.name} paper')
    parts: list[_FluidPart] = []
    if workers > 1 and len(tasks) > 1:
        for part in _in_processes(_fluid_block_task, tasks, workers):
            parts.append(part)
            bar.update(ticks * len(parts))
    else:
        for b, task in enumerate(tasks):
            def tick_done(t: int, done: int = b * ticks) -> None:
                bar.update(done + t)

            parts.append(_fluid_block(**task, tick_done=tick_done))
    bar.close()
    _JOBS_CACHE.clear()
    wall = time.perf_counter() - start
    metrics = {k: np.concatenate([p['metrics'][k] for p in parts], axis=1)
               for k in parts[0]['metrics']}
    theory_out = None
    if ref is not None:
        mse_sum = np.zeros(ticks + 1)
        for p in parts:  # in block order, as sum() did: 0 + a_0 + a_1 + ...
            mse_sum += p['mse_sum']
        distance = np.concatenate([p['distance'] for p in parts], axis=1)
        theory_out = _theory_fit(ref, mse_sum / replicas, scenario.n, distance)
    return SimResult(
        scenario=scenario, mode='paper', redistribution=redistribution, replicas=replicas,
        ticks=ticks, record_ticks=parts[0]['record_ticks'],
        loads=np.concatenate([p['loads'] for p in parts], axis=1),
        queues=np.concatenate([p['queues'] for p in parts], axis=1),
        metrics=metrics, makespan=np.concatenate([p['makespan'] for p in parts]),
        jobs=parts[0]['jobs'], wall_s=wall, theory=theory_out,
        extra={'noise_sampling': parts[0]['noise_sampling'], 'workers': workers,
               'replica_blocks': len(parts)})


_MALLOC_TUNED = False


def _tune_malloc() -> None:
    """Keep the fluid loop's per-tick arrays (0.1-1 MB) off fresh pages (glibc only).

    glibc serves blocks >= 128 KiB by mmap and trims the heap top above 2x the largest
    freed block, so every tick's temporaries page-fault anew (about half the fluid wall
    time). Heap blocks up to 4 MiB and a 128 MiB trim threshold cure that; it holds for the
    process (at most 128 MiB of freed heap kept). A no-op where mallopt is missing.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED or not sys.platform.startswith('linux'):
        return
    _MALLOC_TUNED = True
    try:
        import ctypes
        libc = ctypes.CDLL('libc.so.6')
        libc.mallopt(-1, 128 << 20)  # M_TRIM_THRESHOLD
        libc.mallopt(-3, 4 << 20)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


def _in_processes(task_fn: Any, tasks: list[Any], workers: int) -> Iterator[Any]:
    """``task_fn`` of each task in up to ``workers`` processes, the results in task order."""
    import multiprocessing as mp
    method = 'fork' if 'fork' in mp.get_all_start_methods() else 'spawn'
    with mp.get_context(method).Pool(min(workers, len(tasks))) as pool:
        yield from pool.imap(task_fn, tasks)


def _fluid_block_task(task: _FluidTask) -> _FluidPart:
    return _fluid_block(**task)


def _fluid_block(*, scenario: Scenario, block: int, replicas: int, ticks: int,
                 redistribution: bool, record_every: int, noise_sampling: NoiseSampling,
                 ref: np.ndarray | None, record_dtype: npt.DTypeLike = np.float32,
                 tick_done: Callable[[int], None] | None = None) -> _FluidPart:
    """One block of R fluid replicas for all ticks (flat state, index r * n + i)."""
    _tune_malloc()
    n, R = scenario.n, replicas
    net = _Network(scenario, R, noise_sampling=noise_sampling)
    rng = _block_rng(scenario, block)
    jobs = _shared_jobs(scenario)
    bounds, z0 = jobs.work_by_tick(ticks, n)
    profile = scenario.agents.productivity_start is not None
    step = scenario.protocol.step
    last_arrival = int(jobs.ticks[-1]) if jobs.count else 0
    q = np.tile(np.asarray(scenario.agents.initial_queue, dtype=float) + z0, R)
    hist = np.repeat(q[None, :], net.D, axis=0)  # hist[k] = q(t - k)
    arrived = np.full(R, float(z0.sum()))
    served_cum, created, clipped = np.zeros(R), np.zeros(R), np.zeros(R)
    rec = _record_ticks(ticks, record_every)
    loads: np.ndarray = np.zeros((len(rec), R, n), dtype=record_dtype)
    queues: np.ndarray = np.zeros((len(rec), R, n), dtype=record_dtype)
    metrics = _Metrics(ticks, R)
    makespan = np.full(R, -1, dtype=np.int64)
    mse_sum = np.zeros(ticks + 1)
    distance = np.zeros((ticks + 1, R) if ref is not None else (0, R))

    def observe(t: int, x: np.ndarray, k: int) -> int:
        x2, q2 = x.reshape(R, n), q.reshape(R, n)
        metrics.record(t, q2, float(net.p.sum()), x2, arrived, served_cum, created, clipped)
        if k < len(rec) and rec[k] == t:
            loads[k] = x2
            queues[k] = q2
            k += 1
        if ref is not None:
            d = x2 - ref[t][None, :]
            mse_sum[t] = float(np.einsum('ij,ij->', d, d))
            distance[t] = np.einsum('ij,ij->i', d, d)
        if t >= last_arrival and np.any(makespan < 0):
            empty = (makespan < 0) & (q2.max(axis=1) <= 0)
            makespan[empty] = t
        return k

    x = q * net.invp_flat
    k = observe(0, x, 0)
    for t in range(ticks):
        if profile:
            net.set_productivity(scenario.agents.productivity_at(t))
            x = q * net.invp_flat
        if redistribution:
            draws = net.draw(rng)
            u = net.control(draws, hist, x, float(step.at(t)))
            du = net.p_flat * u
            created += du.reshape(R, n).sum(axis=1)
            q = q + du
            if q.min() < 0:
                neg = np.minimum(q, 0.0)
                clipped -= neg.reshape(R, n).sum(axis=1)
                q -= neg
        q, served = protocol.serve_fluid(q, net.p_flat)
        served_cum += served.reshape(R, n).sum(axis=1)
        lo, hi = bounds[t + 1], bounds[t + 2]
        if hi > lo:
            z = np.bincount(jobs.agents[lo:hi], weights=jobs.complexities[lo:hi],
                            minlength=n)
            q += np.tile(z, R)
            arrived += z.sum()
        if net.D > 1:
            hist[1:] = hist[:-1]
        hist[0] = q
        if profile:
            net.set_productivity(scenario.agents.productivity_at(t + 1))
        x = q * net.invp_flat
        k = observe(t + 1, x, k)
        if tick_done is not None:
            tick_done(t + 1)
    return {'metrics': metrics.a, 'loads': loads, 'queues': queues, 'makespan': makespan,
            'mse_sum': mse_sum, 'distance': distance, 'record_ticks': rec,
            'jobs': int(bounds[ticks + 1]),
            'noise_sampling': 'agent' if net.aggregate else 'link'}


# -- jobs mode ----------------------------------------------------------------------------

JOBS_BLOCK = 50  # jobs-mode replicas per block at most: one engine, one vectorised tick loop
JOBS_BLOCK_JOBS = 2_000_000  # and at most this many jobs per block's engine (~160 MB)


def _simulate_jobs(scenario: Scenario, *, replicas: int, ticks: int, redistribution: bool,
                   record_every: int, progress: bool, theory: bool, workers: int = 1,
                   record_dtype: npt.DTypeLike = np.float32) -> SimResult:
    """Whole jobs in FIFO queues (``jobs.JobQueues``), replicas in blocks.

    Replica r draws its links, delays, noise and round-ups from its own stream
    (``_block_rng(r)``), in the same order as when it runs alone; every replica gets the
    same jobs. Per tick: the flows of the open links (``protocol.link_flows``, oriented so
    work goes from the more to the less loaded end) move whole jobs from the tails of the
    giving queues in one ``transfer`` call (the last job rounded up at random, so moved
    work equals the flow on average), then every agent serves p_i (jobs finished in tick t
    complete at tick t + 1, the first tick they are gone), then the arrivals of tick t + 1
    join.

    A block of replicas (``_jobs_blocks``) shares one engine of B * n agents (agent
    ``r * n + i``, job id ``id * B + r``) and one tick loop vectorised over its replicas;
    an engine's operations act on each agent's queue alone, so every replica's numbers are
    those of the replica run alone, whatever the blocks and ``workers`` (processes over
    the blocks). ``SimResult.engines``: the blocks' engines when they ran in this process
    (``workers == 1``); with workers, each block's ``check()`` runs in its worker instead.
    """
    start = time.perf_counter()
    shared = _jobs_shared(scenario, ticks, theory and redistribution)
    first = np.cumsum([0] + _jobs_blocks(replicas, shared.total_jobs, workers))
    tasks = [_JobsTask(scenario=scenario, first=int(a), count=int(b - a), ticks=ticks,
                       redistribution=redistribution, record_every=record_every,
                       theory=theory and redistribution, record_dtype=record_dtype,
                       keep_engine=workers <= 1 or len(first) <= 2)
             for a, b in zip(first[:-1], first[1:])]
    bar = _Progress(ticks * replicas, enabled=progress, label=f'{scenario.name} jobs')
    parts: list[_JobsPart] = []
    if workers > 1 and len(tasks) > 1:
        for part in _in_processes(_jobs_block_task, tasks, workers):
            parts.append(part)
            bar.update(ticks * int(first[len(parts)]))
    else:
        for task in tasks:
            def tick_done(t: int, done: int = ticks * task['first'],
                          width: int = task['count']) -> None:
                bar.update(done + t * width)

            parts.append(_jobs_block(task, shared, tick_done=tick_done))
    bar.close()
    _JOBS_SHARED.clear()
    return _jobs_result(scenario, shared, parts, replicas=replicas, ticks=ticks,
                        redistribution=redistribution, workers=workers,
                        wall=time.perf_counter() - start)


def _jobs_blocks(replicas: int, jobs: int, workers: int) -> list[int]:
    """Replicas per jobs-mode block: equal blocks (the last one smaller) of at most
    JOBS_BLOCK replicas and JOBS_BLOCK_JOBS jobs, at least one block per worker.

    (The blocks change nothing in the numbers, only the speed and the memory.)
    """
    size = min(JOBS_BLOCK, max(1, JOBS_BLOCK_JOBS // max(jobs, 1)), -(-replicas // workers))
    full, rest = divmod(replicas, size)
    return [size] * full + ([rest] if rest else [])


@dataclass
class _JobsShared:
    """What every jobs-mode block of a run uses: the jobs and the averaged model."""

    jobs: Jobs
    init: Jobs
    bounds: np.ndarray
    ref: np.ndarray | None  # (T+1, n) the averaged model's loads, None without theory

    @property
    def total_jobs(self) -> int:
        return self.init.count + self.jobs.count


_JOBS_SHARED: dict[tuple[str, int, int, str, int, bool], _JobsShared] = {}


def _jobs_shared(scenario: Scenario, ticks: int, theory: bool) -> _JobsShared:
    """The run's ``_JobsShared``, computed once and inherited by forked block workers."""
    key = (scenario.name, scenario.seed, scenario.n, repr(scenario), ticks, theory)
    got = _JOBS_SHARED.get(key)
    if got is None:
        jobs = generate_jobs(scenario)
        got = _JobsShared(jobs=jobs, init=initial_jobs(scenario),
                          bounds=jobs.work_by_tick(ticks, scenario.n)[0],
                          ref=_theory_reference(scenario, ticks) if theory else None)
        _JOBS_SHARED.clear()
        _JOBS_SHARED[key] = got
    return got


class _JobsTask(TypedDict):
    """The arguments of one jobs-mode block (``_jobs_block``), as sent to a worker."""

    scenario: Scenario
    first: int  # the block's first replica
    count: int  # its replicas
    ticks: int
    redistribution: bool
    record_every: int
    theory: bool
    record_dtype: npt.DTypeLike
    keep_engine: bool  # return the engine (in process); else check() it and drop it


class _JobsPart(TypedDict):
    """What one jobs-mode block returns (its replicas along axis 1 / 0 of the arrays)."""

    metrics: dict[str, np.ndarray]
    loads: np.ndarray
    queues: np.ndarray
    makespan: np.ndarray
    distance: np.ndarray | None  # (T+1, B) ||x - ref||^2 per replica (None without ref)
    record_ticks: np.ndarray
    sojourn: np.ndarray  # sojourn times of the completed jobs, by replica, in slot order
    engine: JobQueues | None


def _jobs_block_task(task: _JobsTask) -> _JobsPart:
    return _jobs_block(task, _jobs_shared(task['scenario'], task['ticks'], task['theory']))


_JOBS_EXTRA = ('jobs_in_queue', 'jobs_arrived', 'jobs_completed', 'jobs_moved', 'work_moved')


def _jobs_engine(shared: _JobsShared, n: int, B: int) -> JobQueues:
    """A block's queues at tick 0: the initial jobs, then the arrivals of tick 0."""
    from lb_consensus.core.jobs import JobQueues

    jobs, init, hi0 = shared.jobs, shared.init, int(shared.bounds[1])
    eng = JobQueues(n * B, capacity=max(shared.total_jobs * B, 16))
    if init.count:
        _add_jobs(eng, n, B, init.agents, init.ids, init.complexities, 0)
    if hi0:
        _add_jobs(eng, n, B, jobs.agents[:hi0], init.count + np.arange(hi0),
                  jobs.complexities[:hi0], jobs.ticks[:hi0])
    return eng


def _add_jobs(eng: JobQueues, n: int, B: int, agents: np.ndarray, ids: np.ndarray,
              cx: np.ndarray, ticks: np.ndarray | int) -> None:
    """The same jobs to each of the block's B replicas (job-major: ids stay increasing)."""
    offs = np.arange(B, dtype=np.int64) * n
    flat = (np.asarray(agents, dtype=np.int64)[:, None] + offs[None, :]).ravel()
    fid = (np.asarray(ids, dtype=np.int64)[:, None] * B + np.arange(B)[None, :]).ravel()
    arr = ticks if np.ndim(ticks) == 0 else np.repeat(ticks, B)
    eng.add(flat, fid, np.repeat(cx, B), arr)


def _jobs_block(task: _JobsTask, shared: _JobsShared,
                tick_done: Callable[[int], None] | None = None) -> _JobsPart:
    """One block of B jobs-mode replicas for all ticks (flat agents r * n + i)."""
    scenario, ticks, B = task['scenario'], task['ticks'], task['count']
    n = scenario.n
    run = _JobsBlock(scenario, shared, task)
    eng = _jobs_engine(shared, n, B)
    net = run.net
    jobs, bounds, step = shared.jobs, shared.bounds, scenario.protocol.step
    profile = scenario.agents.productivity_start is not None
    arrived = float(jobs.complexities[:bounds[1]].sum())
    q = eng.queued_work()
    hist = np.repeat(q[None, :], net.D, axis=0)
    for t in range(ticks + 1):
        run.observe(t, eng, q, arrived)
        if t == ticks:
            break
        if profile:
            net.set_productivity(scenario.agents.productivity_at(t))
        if task['redistribution']:
            run.transfer(eng, hist, q * net.invp_flat, t, float(step.at(t)))
        eng.serve(net.p_flat, t + 1)
        lo, hi = bounds[t + 1], bounds[t + 2]
        if hi > lo:
            _add_jobs(eng, n, B, jobs.agents[lo:hi], shared.init.count + np.arange(lo, hi),
                      jobs.complexities[lo:hi], jobs.ticks[lo:hi])
            arrived += float(jobs.complexities[lo:hi].sum())
        q = eng.queued_work()
        if net.D > 1:
            hist[1:] = hist[:-1]
        hist[0] = q
        if profile:
            net.set_productivity(scenario.agents.productivity_at(t + 1))
        if tick_done is not None:
            tick_done(t + 1)
    return run.part(eng, task['keep_engine'])


class _JobsBlock:
    """The records of one jobs-mode block and its per-tick steps (observe, transfer)."""

    def __init__(self, scenario: Scenario, shared: _JobsShared, task: _JobsTask) -> None:
        n, B, ticks = scenario.n, task['count'], task['ticks']
        self.n, self.B, self.shared = n, B, shared
        self.net = _Network(scenario, B, noise_sampling='link')
        self.one = _Network(scenario, 1, noise_sampling='link')  # draws as a lone replica
        base = scenario.rng(PROTOCOL_STREAM).spawn(task['first'] + B)
        self.rngs = base[task['first']:]  # == _block_rng(scenario, first + r)
        self.rec = _record_ticks(ticks, task['record_every'])
        self.k = 0
        self.loads: np.ndarray = np.zeros((len(self.rec), B, n), dtype=task['record_dtype'])
        self.queues: np.ndarray = np.zeros((len(self.rec), B, n), dtype=task['record_dtype'])
        self.metrics = _Metrics(ticks, B, extra=_JOBS_EXTRA)
        self.distance = None if shared.ref is None else np.zeros((ticks + 1, B))
        self.moved_jobs = np.zeros(B, dtype=np.int64)
        self.moved_work = np.zeros(B)

    def _per_replica(self, v: np.ndarray) -> np.ndarray:
        return v.reshape(self.B, self.n).sum(axis=1)

    def observe(self, t: int, eng: JobQueues, q: np.ndarray, arrived: float) -> None:
        """Record tick t: metrics, loads and queues, the distance to the averaged model."""
        B, n, net = self.B, self.n, self.net
        x = q * net.invp_flat
        x2, q2 = x.reshape(B, n), q.reshape(B, n)
        self.metrics.record(t, q2, float(net.p.sum()), x2, np.full(B, arrived),
                            self._per_replica(eng.served_work), np.zeros(B), np.zeros(B))
        a = self.metrics.a
        a['jobs_in_queue'][t] = self._per_replica(eng.queued_count())
        a['jobs_arrived'][t] = self._per_replica(eng.arrived_count)
        a['jobs_completed'][t] = self._per_replica(eng.completed_count)
        a['jobs_moved'][t] = self.moved_jobs
        a['work_moved'][t] = self.moved_work
        if self.k < len(self.rec) and self.rec[self.k] == t:
            self.loads[self.k] = x2
            self.queues[self.k] = q2
            self.k += 1
        if self.distance is not None and self.shared.ref is not None:
            ref = self.shared.ref[t]
            dist = self.distance[t]
            for r in range(B):  # one dot per replica: the same rounding as a lone replica
                d = x[r * n:(r + 1) * n] - ref
                dist[r] = float(d @ d)

    def transfer(self, eng: JobQueues, hist: np.ndarray, x: np.ndarray, t: int,
                 alpha: float) -> None:
        """One tick's transfers of every replica of the block, in one ``transfer`` call.

        The links are laid out replica by replica, each replica's in the order it uses
        alone (fixed links, then the extra links b -> a and a -> b), and each replica
        draws its round-ups from its own stream after its network draws, as alone.
        """
        B, net = self.B, self.net
        draws = _draw_lone(self.one, self.rngs)
        own = draws.noise_own
        x_own = x if np.ndim(own) == 0 else (hist[0] + own) * net.invp_flat
        src, dst, amt = [], [], []
        for g in net.groups(draws):
            y_nb, y_own = net.measured(g, hist, x_own)
            f = protocol.link_flows(alpha, net.p_flat[g.dst], g.b, y_nb, y_own, g.open)
            give = f > 0  # source j -> target i; negative: i -> j
            src.append(np.where(give, g.src, g.dst).reshape(B, -1))
            dst.append(np.where(give, g.dst, g.src).reshape(B, -1))
            amt.append(np.abs(f).reshape(B, -1))
        src_a, dst_a, amt_a = (np.concatenate(v, axis=1) for v in (src, dst, amt))
        keep = amt_a > 0
        per = keep.sum(axis=1)
        if not per.any():
            return
        ru = np.concatenate([rng.random(int(k)) for rng, k in zip(self.rngs, per) if k])
        mv = eng.transfer(src_a[keep], dst_a[keep], amt_a[keep], tick=t, round_up=ru)
        ends = np.cumsum(per)
        for r in np.flatnonzero(per):
            lo, hi = int(ends[r] - per[r]), int(ends[r])
            self.moved_jobs[r] += int(mv.count[lo:hi].sum())
            self.moved_work[r] += float(mv.work[lo:hi].sum())

    def part(self, eng: JobQueues, keep_engine: bool) -> _JobsPart:
        """The block's records, makespans and sojourn times (and engine, or its check)."""
        B, shared = self.B, self.shared
        table = eng.jobs()
        rep = table.job_ids % B
        order = np.argsort(rep, kind='stable')  # by replica, slot order within
        done = table.completion_ticks >= 0
        sojourn = (table.completion_ticks - table.arrival_ticks)[order][done[order]]
        last = np.full(B, -1, dtype=np.int64)
        np.maximum.at(last, rep, table.completion_ticks)
        all_done = (self._per_replica(eng.completed_count)
                    == self._per_replica(eng.arrived_count))
        last_arrival = int(shared.jobs.ticks[-1]) if shared.jobs.count else 0
        makespan = np.where(all_done & (last >= last_arrival), np.maximum(last, 0), -1)
        if shared.total_jobs == 0:
            makespan[:] = 0
        if not keep_engine:
            eng.check()
        return {'metrics': self.metrics.a, 'loads': self.loads, 'queues': self.queues,
                'makespan': makespan.astype(np.int64), 'distance': self.distance,
                'record_ticks': self.rec,
                'sojourn': sojourn, 'engine': eng if keep_engine else None}


def _draw_lone(one: _Network, rngs: list[np.random.Generator]) -> _Draws:
    """Each replica's ``one.draw(rng)`` (a lone replica's network), as one block's draws.

    The common case (no random extra links, link probabilities and delays all 0, 1/2 or
    1) makes the same generator calls per replica as ``_Network.draw`` and decodes the
    bits for all replicas at once; any other network calls ``draw`` per replica.
    """
    if not _lone_fast(one):
        return _merge_draws([one.draw(rng) for rng in rngs], one.n)
    B, Ef, n = len(rngs), one.Ef, one.n
    nbytes = (Ef + 7) // 8
    draw_open, draw_delay = not one.all_open, one.D > 1
    kind, so, sn = one.noise_kind, one.sigma_own, one.sigma_nb
    noise = protocol.noise if one.noisy else None
    ob: list[bytes] = []
    db: list[bytes] = []
    own: list[np.ndarray | float] = []
    fix: list[np.ndarray | float] = []
    for rng in rngs:  # the calls of _Network.draw, in its order
        if draw_open:
            ob.append(rng.bytes(nbytes))
        if draw_delay:
            db.append(rng.bytes(nbytes))
        if noise is not None:
            own.append(noise(rng, kind, so, n))
            fix.append(noise(rng, kind, sn, Ef))

    def bits(chunks: list[bytes]) -> np.ndarray:  # _random_bits of each replica, (B, Ef)
        raw = np.frombuffer(b''.join(chunks), dtype=np.uint8).reshape(B, nbytes)
        return np.unpackbits(raw, axis=1, count=Ef)

    open_fixed = None
    if draw_open:  # _categorical with thresholds 0, 1/2, 1: open iff U < p
        c = one.open_cum[0]
        open_fixed = (np.where(c <= 0.0, 1, np.where(c >= 1.0, 0, bits(ob))) == 0).ravel()
    delay = bits(db).ravel() if draw_delay else None
    cat = _concat_or_scalar
    return _Draws(open_fixed, None, None, delay, None, cat(own) if own else 0.0,
                  cat(fix) if fix else 0.0, 0.0, None)


def _lone_fast(one: _Network) -> bool:
    """Whether ``_draw_lone`` can decode a lone replica's draws for all replicas at once."""
    p = one.open_cum
    half = bool(np.all((p == 0.0) | (p == 0.5) | (p == 1.0)))
    return one.K == 0 and one.Ef > 0 and half and (one.D == 1 or one.delay_half)


def _concat_or_scalar(arrays: list[Any]) -> Any:
    """One array from per-replica arrays; None or a scalar (no noise) stays as it is."""
    if arrays[0] is None or np.ndim(arrays[0]) == 0:
        return arrays[0]
    return np.concatenate(arrays)


def _merge_draws(parts: list[_Draws], n: int) -> _Draws:
    """Lone replicas' draws as the draws of one block (``_Draws``' flat layout)."""
    cat = _concat_or_scalar
    p0 = parts[0]
    out = _Draws(cat([p.open_fixed for p in parts]), None, None,
                 cat([p.delay_fixed for p in parts]), None,
                 cat([p.noise_own for p in parts]), cat([p.noise_fixed for p in parts]),
                 0.0, None)
    if p0.pair_a is not None:
        K = len(p0.pair_a)
        offs = np.arange(len(parts), dtype=np.int64) * n
        a = np.concatenate([p.pair_a for p in parts]).reshape(-1, K) + offs[:, None]
        b = np.concatenate([p.pair_b for p in parts]).reshape(-1, K) + offs[:, None]
        out.pair_a, out.pair_b = a.ravel(), b.ravel()
        out.pair_ab = np.concatenate((out.pair_a, out.pair_b, out.pair_a))
        if p0.delay_extra is not None:  # per replica [b -> a (K), a -> b (K)]
            dx: list[np.ndarray] = [p.delay_extra for p in parts]  # type: ignore[misc]
            out.delay_extra = np.concatenate([d[:K] for d in dx] + [d[K:] for d in dx])
        if isinstance(p0.noise_extra, np.ndarray):
            nx: list[np.ndarray] = [p.noise_extra for p in parts]  # type: ignore[misc]
            out.noise_extra = np.concatenate([w[:K] for w in nx] + [w[K:] for w in nx])
        else:
            out.noise_extra = p0.noise_extra
    return out


def _jobs_result(scenario: Scenario, shared: _JobsShared, parts: list[_JobsPart], *,
                 replicas: int, ticks: int, redistribution: bool, workers: int,
                 wall: float) -> SimResult:
    """The run's result from its blocks (sojourn statistics over all completed jobs)."""
    so = np.concatenate([p['sojourn'] for p in parts])
    sojourn: Sojourn | None = None
    if so.size:
        sojourn = {'completed': int(so.size), 'mean': float(so.mean()),
                   'median': float(np.median(so)), 'p95': float(np.percentile(so, 95)),
                   'max': float(so.max())}
    distance = None
    theory_out = None
    if shared.ref is not None:
        distance = np.concatenate([p['distance'] for p in parts], axis=1)
        mse_sum = np.zeros(ticks + 1)
        for r in range(replicas):  # replica after replica, as the sum always ran
            mse_sum += distance[:, r]
        theory_out = _theory_fit(shared.ref, mse_sum / replicas, scenario.n, distance)
    arriving = int(shared.bounds[ticks + 1])
    metrics = {k: np.concatenate([p['metrics'][k] for p in parts], axis=1)
               for k in parts[0]['metrics']}
    engines = [p['engine'] for p in parts if p['engine'] is not None]
    extra: SimExtra = {'noise_sampling': 'link', 'arriving_jobs': arriving,
                       'initial_jobs': shared.init.count}
    if replicas > 1:
        extra['workers'] = workers
        extra['replica_blocks'] = len(parts)
    return SimResult(scenario=scenario, mode='jobs', redistribution=redistribution,
                     replicas=replicas, ticks=ticks,
                     record_ticks=parts[0]['record_ticks'],
                     loads=np.concatenate([p['loads'] for p in parts], axis=1),
                     queues=np.concatenate([p['queues'] for p in parts], axis=1),
                     metrics=metrics,
                     makespan=np.concatenate([p['makespan'] for p in parts]),
                     jobs=shared.init.count + arriving, wall_s=wall, sojourn=sojourn,
                     theory=theory_out, engines=engines, extra=extra)


# -- the reference: one Python loop per agent ---------------------------------------------

# a link group as Python lists: in-links per agent, sources, weights, delays, noise, open
_ListGroup = tuple[list[list[int]], list[int], list[float], list[int], list[float],
                   list[bool] | None]

def reference_fluid(scenario: Scenario, *, ticks: int | None = None, replicas: int = 1,
                    redistribution: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The fluid model with one Python loop per agent (``protocol.local_voting``).

    Consumes the same random draws as ``simulate(..., noise_sampling='link')`` and returns
    (loads, queues), each (ticks+1, R, n) float64, equal to the vectorised run's. For tests
    and the benchmark; slow by design. (Constant productivities only.)
    """
    if scenario.agents.productivity_start is not None:
        raise ValueError('reference_fluid: constant productivities only')
    ticks = scenario.ticks if ticks is None else int(ticks)
    n, R = scenario.n, replicas
    N = n * R
    if replicas > BLOCK:
        raise ValueError(f'reference_fluid: at most {BLOCK} replicas (one block)')
    net = _Network(scenario, R, noise_sampling='link')
    rng = _block_rng(scenario, 0)
    jobs = generate_jobs(scenario)
    bounds, z0 = jobs.work_by_tick(ticks, n)
    step = scenario.protocol.step
    p = net.p_flat.tolist()
    invp = net.invp_flat.tolist()
    q = np.tile(np.asarray(scenario.agents.initial_queue, float) + z0, R).tolist()
    hist = [list(q) for _ in range(net.D)]  # hist[k]: q(t - k)
    out_q = np.zeros((ticks + 1, R, n))
    out_q[0] = np.reshape(q, (R, n))
    for t in range(ticks):
        if redistribution:
            draws = net.draw(rng)
            alpha = float(step.at(t))
            noise_own = draws.noise_own
            own: list[float] = (noise_own.tolist() if isinstance(noise_own, np.ndarray)
                                else [0.0] * N)
            # each group's in-links per agent, as Python lists
            groups: list[_ListGroup] = []
            for g in net.groups(draws):
                m = len(g.src)
                into: list[list[int]] = [[] for _ in range(N)]
                for e, d in enumerate(g.dst.tolist()):
                    into[d].append(e)
                groups.append((
                    into, g.src.tolist(), g.b.tolist(),
                    [0] * m if g.delay is None else g.delay.tolist(),
                    g.noise.tolist() if isinstance(g.noise, np.ndarray) else [0.0] * m,
                    None if g.open is None else g.open.tolist()))
            new_q = list(q)
            for i in range(N):
                y_own = (hist[0][i] + own[i]) * invp[i]
                u = 0.0
                for into, src, b, delay, noise, is_open in groups:
                    links = into[i]
                    y_nb = [(hist[delay[e]][src[e]] + noise[e]) * invp[src[e]] for e in links]
                    mask = None if is_open is None else [is_open[e] for e in links]
                    u = u + protocol.local_voting(alpha, [b[e] for e in links], y_nb, y_own,
                                                  mask)
                new_q[i] = max(q[i] + p[i] * u, 0.0)
            q = new_q
        q = [qi - min(qi, pi) for qi, pi in zip(q, p)]
        lo, hi = bounds[t + 1], bounds[t + 2]
        if hi > lo:
            z = np.bincount(jobs.agents[lo:hi], weights=jobs.complexities[lo:hi],
                            minlength=n).tolist()
            q = [qi + z[i % n] for i, qi in enumerate(q)]
        hist = [list(q)] + hist[:-1]
        out_q[t + 1] = np.reshape(q, (R, n))
    return out_q * net.invp_flat.reshape(R, n), out_q
