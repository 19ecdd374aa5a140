"""The averaged models of the paper for a scenario: A_max, spectra, x*, T(eps), A3, trajectories.

Pure numpy/scipy (scipy imported where it is used: the ODE, A3 and decreasing steps, so that
lb-sim's averaged-model reference does not load it). Everything is computed for two
*variants* of the averaged generator:

- ``printed``: the matrix R the paper prints for the six-node case (eq. Nat_14): off-diagonal
  entries P(j -> i) b^{ij} with the paper's weights b^{ij} = p_j / p_i, diagonal
  -sum_j P(j -> i). This is the queue-space unit-weight protocol written in loads
  (x = q / p, dq/dtau = -L(P) q), so it ignores ``protocol.weights`` and ``protocol.mode``;
- ``protocol``: what the code runs for the scenario (``lb_consensus.core.protocol``). Mode
  ``paper`` (the fluid equations Nat_12): the Laplacian of A_max, diagonal -sum_j a^{ij};
  mode ``jobs``: each link j -> i moves the work alpha p_i b (x_j(t - k) - x_i) from j to i,
  which conserves sum_i p_i x_i.

Delays (A2d) are handled with the paper's extended state X_t = [x_t, x_{t-1}, ..,
x_{t-dmax}] (n_bar = n (dmax + 1)). The generator's first block row is [G_0, .., G_dmax]
(loads of delay k enter through G_k); the one-step matrix of the averaged discrete model
(Nat_10_Zt / Nat_T8dicr, with the sign corrected) is M(alpha) = U + alpha [G; 0] and the
continuous-time matrix is K = (M - I) / alpha = [[G_0, G_1, ..], [I/alpha, -I/alpha, ..], ..]
(for dmax = 0 simply K = G_0 = -L). ``collapsed`` is the n x n matrix sum_k G_k (the
delay-free averaged ODE e2).

Conventions as in ``lb_consensus.core.scenario``: agents 0..n-1, a link (source j, target i)
is the paper's (j, i), entry a^{i, j}; loads x = q / p in ticks; tau_t = alpha_0 + .. +
alpha_{t-1}. The productivities are the stabilised ``agents.productivity`` (a productivity
profile is not modelled).
"""

from __future__ import annotations

from collections.abc import Callable
import math
from typing import get_args, Literal, TypedDict

import numpy as np

from lb_consensus.core.protocol import edge_weights
from lb_consensus.core.scenario import (Mode, Scenario, ScenarioError, StepKind, StepSize,
                                        VARIANTS, Variant, WeightRule)

__all__ = [
    'VARIANTS', 'KINDS', 'PAPER_SIX_NODE', 'link_probabilities', 'delay_probabilities',
    'delay_blocks', 'a_max', 'generator_blocks', 'collapsed_generator', 'discrete_matrix',
    'continuous_matrix', 'spectrum', 'consensus_values', 'initial_loads', 'mean_arrivals',
    'time_to_consensus', 'ticks_for_tau', 'step_condition', 'a3_check',
    'averaged_trajectory', 'analyse', 'Variant', 'TrajectoryKind', 'XStarName',
    'Spectrum', 'ConsensusValues', 'StepCondition', 'A3Check', 'TheoryReport',
    'StepReport', 'VariantReport', 'CollapsedReport', 'DiscreteReport', 'XStarReport',
    'ConsensusTime', 'StepConditionReport', 'PaperSixNode', 'PaperSixNodeReport',
]

# VARIANTS: the generators modelled, 'printed' and 'protocol' (the Variant Literal, defined
# with the package's other vocabularies in core.scenario)
TrajectoryKind = Literal['discrete', 'ode']  # averaged_trajectory's model
KINDS: tuple[TrajectoryKind, ...] = get_args(TrajectoryKind)
XStarName = Literal['mean_x0', 'lemma', 'work_conserving']  # the x* a T(eps) is taken for


# -- the results, as typed dicts (the keys are those of lb-theory --json) ------------------

class Spectrum(TypedDict):
    """``spectrum``: eigenvalues (complex arrays, sorted) of K and of the collapsed generator."""

    dimension: int  # n_bar = n (dmax + 1), or n for the collapsed fallback (see ``note``)
    eigenvalues: np.ndarray
    lambda2: complex | None  # None: no eigenvalue with |Re| above the tolerance
    zero_eigenvalues: int
    unstable_eigenvalues: int
    collapsed_eigenvalues: np.ndarray
    collapsed_lambda2: complex | None
    alpha: float  # alpha_0
    discrete_radius: float  # max |1 + alpha mu| over the nonzero eigenvalues mu of K
    note: str  # '' or why the collapsed generator stands in for K


class ConsensusValues(TypedDict):
    """``consensus_values``: the x* candidates; ``lemma`` and the limit need null dim 1."""

    mean_x0: float
    work_conserving: float
    null_dimension: int
    lemma: float | None
    limit: np.ndarray | None  # (n,) the averaged discrete model's limit
    limit_is_consensus: bool | None
    left_eigenvector: np.ndarray | None  # z, normalised to sum 1


class StepCondition(TypedDict):
    """``step_condition``: alpha < 1 / d_max, and with the generator's diagonal."""

    alpha: float
    d_max: float
    bound: float  # 1 / d_max (inf when d_max = 0)
    holds: bool
    generator_d_max: float
    generator_bound: float
    generator_holds: bool


class StepConditionReport(TypedDict):
    """``StepCondition`` in the report: an infinite bound is None (JSON has no inf)."""

    alpha: float | None  # alpha_0 (the constant alpha, or a / b)
    d_max: float | None  # max_i sum_j a_max^{ij} over all delay columns (Nat_dmax)
    bound: float | None  # 1 / d_max; None when d_max = 0 (infinite)
    holds: bool  # alpha * d_max < 1
    generator_d_max: float | None  # max_i |G_0[i, i]|
    generator_bound: float | None  # 1 / generator_d_max; None when it is 0 (infinite)
    generator_holds: bool  # alpha * generator_d_max < 1


class A3Check(TypedDict):
    """``a3_check``: a spanning tree of (N, E_max) and a nonzero A_max entry per link."""

    spanning_tree: bool  # (N, E_max) has a spanning tree: exactly one source component
    root: int | None  # smallest agent of the one source component; None: no spanning tree
    source_components: int  # strongly connected components with no link coming in from outside
    links: int  # ordered pairs j -> i with P(j -> i) > 0 (the links of E_max)
    links_without_entry: int  # links of E_max whose A_max entries are all 0 (every delay k)
    holds: bool  # A3: spanning tree and links_without_entry == 0


class ConsensusTime(TypedDict):
    """One T(eps) entry of a variant: for one eps and one x*; None where lambda2 or x* is."""

    eps: float  # the eps of T(eps)
    x_star: XStarName  # which x* candidate x_star_value is (see XStarReport)
    x_star_value: float | None  # that x* (a load); None: the candidate is undefined (lemma)
    T_tau: float | None  # T(eps) by NL_Teps, tau units (0: x0 is already an eps-consensus)
    T_ticks: float | None  # T_tau / alpha in ticks; None for a decreasing step
    T_first_tick: int | None  # first tick t with tau_t >= T_tau; None beyond 10^15 ticks
    T33_tau: float | None  # T33-1's T(eps / 4), tau units
    T33_ticks: float | None  # T33_tau / alpha in ticks; None for a decreasing step
    T33_first_tick: int | None  # first tick t with tau_t >= T33_tau; None beyond 10^15 ticks


class CollapsedReport(TypedDict):
    """The collapsed n x n generator's eigenvalues, as [re, im] pairs."""

    eigenvalues: list[list[float]]  # [re, im] pairs of sum_k G_k (n), by decreasing real part
    lambda2: list[float] | None  # [re, im] of its lambda2; None: no eigenvalue off the axis


class DiscreteReport(TypedDict):
    """The averaged discrete model's spectral radius at alpha_0."""

    alpha: float  # alpha_0 (the constant alpha, or a / b for a decreasing step)
    spectral_radius: float  # max |1 + alpha mu| over the nonzero eigenvalues mu of K
    converges: bool  # spectral_radius < 1


class XStarReport(TypedDict):
    """``ConsensusValues`` in the report (JSON: the limit as a list, no left eigenvector)."""

    mean_x0: float  # mean of the initial loads x0 (the x* of the paper's T)
    lemma: float | None  # z^T x0 / z^T 1, z the left null vector; None: null_dimension != 1
    work_conserving: float  # sum q0 / sum p (the balanced load; the jobs-mode consensus)
    null_dimension: int  # dimension of the null space of the collapsed generator sum_k G_k
    limit: list[float] | None  # (n,) limit loads of the discrete model; None: null dim != 1
    limit_is_consensus: bool | None  # right null vector constant (None: null_dimension != 1)


class VariantReport(TypedDict):
    """One variant's part of ``analyse``: spectrum, x*, T(eps) entries, step condition."""

    generator: str  # which generator, in words
    dimension: int  # n_bar = n (max_delay + 1); n when the collapsed one stands in (note)
    eigenvalues: list[list[float]]  # of K, [re, im] pairs, by decreasing real part
    lambda2: list[float] | None  # [re, im]; None: no eigenvalue with |Re| above the tolerance
    abs_re_lambda2: float | None  # |Re lambda2|, per tau; None with lambda2
    zero_eigenvalues: int  # eigenvalues of K with |mu| <= the tolerance
    unstable_eigenvalues: int  # eigenvalues of K with Re mu > the tolerance
    collapsed: CollapsedReport  # the delay-free n x n generator sum_k G_k
    discrete: DiscreteReport  # the averaged discrete model Z_{t+1} = M(alpha_0) Z_t
    x_star: XStarReport  # the x* candidates and the limit (no service, no arrivals)
    conserves_work: bool  # p^T sum_k G_k = 0: sum p_i x_i is invariant
    consensus_is_equilibrium: bool  # sum_k G_k 1 = 0: equal loads stay equal
    T: list[ConsensusTime]  # per eps, per x* (mean_x0, lemma, work_conserving)
    step_condition: StepConditionReport  # alpha_0 < 1 / d_max for this variant
    note: str  # '' or why the collapsed generator stands in for K


class StepReport(TypedDict):
    """The scenario's step size."""

    kind: StepKind  # 'constant': alpha; 'decreasing': alpha_t = a / (t + b)
    alpha: float  # the constant step (used only for kind constant)
    a: float  # numerator of a / (t + b) (used only for kind decreasing)
    b: float  # offset of a / (t + b) in ticks (used only for kind decreasing)
    max_alpha: float  # alpha_0: alpha, or a / b for a decreasing step


class PaperSixNode(TypedDict):
    """The paper's printed six-node numbers (``PAPER_SIX_NODE``); T by eps."""

    eigenvalues: list[list[float]]
    abs_re_lambda2: float
    T: dict[float, float]


class PaperSixNodeReport(TypedDict):
    """``PaperSixNode`` in the report: the T keys as strings (JSON object keys)."""

    eigenvalues: list[list[float]]  # the paper's eigenvalues of the 12 x 12 K, [re, im]
    abs_re_lambda2: float  # the paper's rounded |Re lambda2| (0.7737)
    T: dict[str, float]  # str(eps) -> the paper's T(eps), tau units


class TheoryReport(TypedDict):
    """``analyse``: the scenario's numbers, A3 and one report per variant (lb-theory --json)."""

    scenario: str  # scenario name
    n: int  # number of agents
    max_delay: int  # d_max of the measurements: the largest delay, ticks
    delay_probabilities: list[float]  # p_k for k = 0..max_delay (per-link overrides not shown)
    weights: WeightRule  # protocol.weights: the rule for b^{ij}
    mode: Mode  # protocol.mode: 'paper' fluid Nat_12, 'jobs' whole jobs
    step: StepReport  # the step size alpha_t
    eps: list[float]  # the eps values T(eps) is given for
    initial_loads: list[float]  # x0 = q0 / p per agent (initial jobs as expected work)
    a3: A3Check  # assumption A3 on (N, E_max)
    variants: dict[Variant, VariantReport]  # variant -> its numbers (the ones --variant asks for)
    paper_six_node: PaperSixNodeReport  # the paper's printed six-node numbers, for comparison


# The paper's printed numbers for the six-node case (Sec. IV-D): the eigenvalues of the
# delay-extended 12 x 12 model, |Re lambda2| and T(eps) by NL_Teps (tau units).
PAPER_SIX_NODE: PaperSixNode = {
    'eigenvalues': [[0.0, 0.0], [-0.7737, 0.9522], [-0.7737, -0.9522], [-1.7281, 0.3929],
                    [-1.7281, -0.3929], [-10.5, 0.0], [-10.1419, 0.4882],
                    [-10.1419, -0.4882], [-9.6064, 0.2235], [-9.6064, -0.2235],
                    [-1.0, 0.0], [-10.0, 0.0]],
    'abs_re_lambda2': 0.7737,
    'T': {0.1: 12.8883, 1.0: 11.4003},
}

# Above this extended dimension the full spectrum of K is not computed (dense eig is O(n^3));
# the n x n collapsed generator is used instead, and the result says so.
MAX_DENSE = 6000


def _check_variant(variant: str) -> Variant:
    if variant not in VARIANTS:
        raise ScenarioError(f'variant: {variant!r} is not allowed; expected one of '
                            f'{", ".join(VARIANTS)}')
    return variant


# -- the matrices ---------------------------------------------------------------------------

def link_probabilities(scenario: Scenario) -> np.ndarray:
    """P[i, j]: the probability that link j -> i (i hears j) is open in a tick (0: no link).

    ``ring_random``: 1 on the ring (both directions); every other ordered pair gets the
    per-tick extra-pair probability (a random extra link is bidirectional).
    """
    n = scenario.n
    links = scenario.links
    prob = np.zeros((n, n))
    if links.kind == 'ring_random':
        prob[:] = links.extra_pair_probability(n)
    src, dst, p = links.edge_arrays(n)
    prob[dst, src] = p
    np.fill_diagonal(prob, 0.0)
    return prob


def delay_probabilities(scenario: Scenario) -> np.ndarray:
    """p_k^{ij} as an array [k, i, j] (k = 0..dmax), with the per-link overrides applied."""
    n = scenario.n
    base = np.asarray(scenario.measurement.delay_probabilities, dtype=float)
    pk = np.broadcast_to(base[:, None, None], (base.size, n, n)).copy()
    for source, target, ps in scenario.measurement.link_delay_probabilities:
        pk[:, target, source] = ps
    return pk


def _weights(scenario: Scenario, variant: Variant) -> np.ndarray:
    """b^{ij} for every pair (dense); the printed variant always uses the paper's p_j / p_i."""
    p = np.asarray(scenario.agents.productivity, dtype=float)
    rule = 'paper' if variant == 'printed' else scenario.protocol.weights
    return edge_weights(rule, p[None, :], p[:, None])


def delay_blocks(scenario: Scenario, *, variant: Variant = 'protocol') -> np.ndarray:
    """The blocks A_k[i, j] = P(j -> i) p_k^{ij} b^{ij} of A_max, shape (dmax + 1, n, n)."""
    _check_variant(variant)
    prob = link_probabilities(scenario)
    return delay_probabilities(scenario) * (prob * _weights(scenario, variant))[None]


def a_max(scenario: Scenario, *, variant: Variant = 'protocol') -> np.ndarray:
    """The paper's A_max with the delay extension: a^{i, j + k n}, shape (n, n (dmax + 1)).

    (The paper's matrix is n_bar x n_bar with zero rows for the fictitious agents; only the
    first n rows are returned.)
    """
    blocks = delay_blocks(scenario, variant=variant)
    return np.concatenate(list(blocks), axis=1)


def generator_blocks(scenario: Scenario, *, variant: Variant = 'protocol') -> np.ndarray:
    """G_k (shape (dmax + 1, n, n)): dx_t/dtau = sum_k G_k x_{t-k}, the averaged load dynamics.

    printed: G_0 = A_0 - diag(sum_j P(j -> i)); protocol/paper: G_0 = A_0 - diag(sum a^{ij})
    (the Laplacian of A_max); protocol/jobs: the flow generator (see the module docstring).
    The delayed blocks G_k (k >= 1) carry A_k, plus, for jobs, the source's delayed load.
    """
    _check_variant(variant)
    blocks = delay_blocks(scenario, variant=variant)
    gen = blocks.copy()
    if variant == 'printed':
        gen[0] -= np.diag(link_probabilities(scenario).sum(axis=1))
        return gen
    gen[0] -= np.diag(blocks.sum(axis=(0, 2)))
    if scenario.protocol.mode == 'jobs':
        p = np.asarray(scenario.agents.productivity, dtype=float)
        # W_k[i, j] = P p_k p_i b: expected work per unit tau on link j -> i (delay k)
        work = blocks * p[None, :, None]
        # the source j loses W_k[i, j] (x_j(t - k) - x_i(t)) / p_j
        gen[0] += work.sum(axis=0).T / p[:, None]
        for k in range(work.shape[0]):
            gen[k] -= np.diag(work[k].sum(axis=0) / p)
    return gen


def collapsed_generator(scenario: Scenario, *, variant: Variant = 'protocol') -> np.ndarray:
    """sum_k G_k: the n x n generator with the delays averaged out (the ODE e2 / R)."""
    return generator_blocks(scenario, variant=variant).sum(axis=0)


def _first_row(scenario: Scenario, variant: Variant) -> np.ndarray:
    return np.concatenate(list(generator_blocks(scenario, variant=variant)), axis=1)


# The averaged discrete model of a fluid scenario with at least this many agents applies
# its generator without the dense first block row (``_FluidGenerator``: ring_1024's row is
# 16 MB, read every tick); smaller scenarios keep the dense product, bit for bit.
STRUCTURED_MIN_N = 256
LOW_RANK_RTOL = 1e-13  # max |B - Q V| / max |B| a low-rank weight matrix must meet
LOW_RANK_RANKS = (16, 32, 64)  # the ranks tried: a random range of B, checked entrywise


def _generator(scenario: Scenario, variant: Variant) -> Callable[[np.ndarray], np.ndarray]:
    """z -> [G_0, .., G_dmax] z (z = [x_t, .., x_{t-dmax}] flat): ``_FluidGenerator`` for
    the protocol variant in paper mode from STRUCTURED_MIN_N agents, else the dense row."""
    if (variant == 'protocol' and scenario.protocol.mode == 'paper'
            and scenario.n >= STRUCTURED_MIN_N):
        return _FluidGenerator(scenario)
    return _first_row(scenario, variant).__matmul__


def _sparse_pairs(scenario: Scenario, c: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(targets i, sources j, P(j -> i), p_k^{ij} (K, m)) of the pairs i != j whose entry
    differs from the uniform one: the fixed links and the per-link delay overrides.

    As ``link_probabilities`` and ``delay_probabilities``: the last of repeated links and
    of repeated overrides wins; a pair that only has an override keeps probability ``c``.
    """
    n = scenario.n
    src, dst, prob = scenario.links.edge_arrays(n)
    keys, first = np.unique((dst * n + src)[::-1], return_index=True)
    P = prob[::-1][first]
    keep = keys // n != keys % n
    keys, P = keys[keep], P[keep]
    over = {int(t) * n + int(s): ps
            for s, t, ps in scenario.measurement.link_delay_probabilities if s != t}
    if over:
        extra = np.setdiff1d(np.fromiter(over, dtype=np.int64, count=len(over)), keys)
        keys = np.concatenate([keys, extra])
        P = np.concatenate([P, np.full(len(extra), c)])
    base = np.asarray(scenario.measurement.delay_probabilities, dtype=float)
    pk = np.repeat(base[:, None], len(keys), axis=1)
    if over:
        where = {k: e for e, k in enumerate(keys.tolist())}
        for key, ps in over.items():
            pk[:, where[key]] = ps
    return keys // n, keys % n, P, pk


def _low_rank(m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(Q, V) with m = Q V within LOW_RANK_RTOL entrywise (Q an orthonormal basis of a
    random range of m), or None when no rank of LOW_RANK_RANKS below n / 2 does it.

    The random test matrix comes from a fixed seed: the same m, the same factors.
    """
    scale = float(np.abs(m).max())
    rng = np.random.default_rng(0)
    for r in LOW_RANK_RANKS:
        if 2 * r > min(m.shape):
            break
        q, _ = np.linalg.qr(m @ rng.standard_normal((m.shape[1], r)))
        v = q.T @ m
        if float(np.abs(m - q @ v).max()) <= LOW_RANK_RTOL * scale:
            return q, v
    return None


class _FluidGenerator:
    """z -> [G_0, .., G_dmax] z for the protocol variant in paper mode, no dense row.

    G_k = A_k - [k = 0] diag(d), d_i = sum_k sum_j A_k[i, j] (``generator_blocks``). Every
    pair j -> i (i != j) not listed has the extra-pair probability c (``ring_random``; 0
    for listed links) and the base delay probabilities p_k, so A_k = c p_k (B - diag B)
    + S_k with B[i, j] = b^{ij} for all pairs and S_k sparse: on the fixed links and the
    per-link delay overrides, their entry of A_k minus the uniform one. B is applied as a
    low-rank Q V when that holds within LOW_RANK_RTOL (``_low_rank``; harmonic weights on
    productivities in [0.5, 1.5]: rank 9, paper and unit weights: rank 1), else densely.
    Equal to the dense product up to rounding and LOW_RANK_RTOL (tested to 1e-9).
    """

    def __init__(self, scenario: Scenario) -> None:
        n = self.n = scenario.n
        p = np.asarray(scenario.agents.productivity, dtype=float)
        rule = scenario.protocol.weights
        self.base = np.asarray(scenario.measurement.delay_probabilities, dtype=float)
        K = self.base.size
        self.c = c = scenario.links.extra_pair_probability(n)
        rows, cols, P, pk = _sparse_pairs(scenario, c)
        b = edge_weights(rule, p[cols], p[rows])
        corr = pk * (P * b)[None, :] - (c * self.base)[:, None] * b[None, :]  # (K, m)
        self.rows = np.tile(rows, K)
        self.cols = (cols[None, :] + n * np.arange(K)[:, None]).ravel()
        self.vals = corr.ravel()
        d = np.bincount(rows, weights=corr.sum(axis=0), minlength=n)
        self.low: tuple[np.ndarray, np.ndarray] | None = None
        self.dense: np.ndarray | None = None
        if c > 0:
            B = edge_weights(rule, p[None, :], p[:, None])
            self.diag = np.diagonal(B).copy()
            d += c * float(self.base.sum()) * (B.sum(axis=1) - self.diag)
            self.low = _low_rank(B)
            self.dense = B if self.low is None else None
        self.d = d

    def __call__(self, z: np.ndarray) -> np.ndarray:
        n = self.n
        out = np.bincount(self.rows, weights=self.vals * z[self.cols], minlength=n)
        if self.c > 0:
            w = self.base[0] * z[:n]
            for k in range(1, self.base.size):
                w += self.base[k] * z[k * n:(k + 1) * n]
            if self.low is not None:
                bw = self.low[0] @ (self.low[1] @ w)
            else:
                assert self.dense is not None
                bw = self.dense @ w
            bw -= self.diag * w
            bw *= self.c
            out += bw
        out -= self.d * z[:n]
        return out


def _shift(n: int, dmax: int) -> np.ndarray:
    """U of eq. Nat_9: x_t stays, x_{t-k} <- x_{t-k+1}."""
    nb = n * (dmax + 1)
    u = np.zeros((nb, nb))
    u[:n, :n] = np.eye(n)
    for k in range(1, dmax + 1):
        u[k * n:(k + 1) * n, (k - 1) * n:k * n] = np.eye(n)
    return u


def discrete_matrix(scenario: Scenario, alpha: float | None = None, *,
                    variant: Variant = 'protocol') -> np.ndarray:
    """M(alpha) = U + alpha [G; 0]: one tick of the averaged discrete model Z_{t+1} = M Z_t.

    ``alpha`` defaults to the step's largest value (alpha_0; the constant alpha).
    """
    alpha = scenario.protocol.step.max_alpha if alpha is None else float(alpha)
    n, dmax = scenario.n, scenario.measurement.max_delay
    m = _shift(n, dmax)
    m[:n] += alpha * _first_row(scenario, variant)
    return m


def continuous_matrix(scenario: Scenario, alpha: float | None = None, *,
                      variant: Variant = 'protocol') -> np.ndarray:
    """K = (M(alpha) - I) / alpha: the continuous-time matrix (for dmax = 0 simply -L = G_0)."""
    alpha = scenario.protocol.step.max_alpha if alpha is None else float(alpha)
    n, dmax = scenario.n, scenario.measurement.max_delay
    k = (_shift(n, dmax) - np.eye(n * (dmax + 1))) / alpha
    k[:n] = _first_row(scenario, variant)
    return k


# -- spectrum and consensus ---------------------------------------------------------------

def _sorted(values: np.ndarray) -> np.ndarray:
    """Eigenvalues by decreasing real part, then by decreasing imaginary part (+ first)."""
    values = np.asarray(values, dtype=complex)
    order = np.lexsort((-np.round(values.imag, 8), -np.round(values.real, 8)))
    return values[order]


def _pairs(values: np.ndarray) -> list[list[float]]:
    return [[_clean(v.real), _clean(v.imag)] for v in values]


def _clean(v: float, tol: float = 1e-12) -> float:
    return 0.0 if abs(v) < tol else float(v)


def _lambda2(values: np.ndarray, tol: float) -> complex | None:
    """The eigenvalue closest to the imaginary axis with |Re| > tol (imaginary part >= 0)."""
    nonzero = values[np.abs(values.real) > tol]
    if nonzero.size == 0:
        return None
    best = np.min(np.abs(nonzero.real))
    near = nonzero[np.abs(np.abs(nonzero.real) - best) <= 1e-9 * max(1.0, best)]
    return complex(near[np.argmax(near.imag)])


def spectrum(scenario: Scenario, *, variant: Variant = 'protocol') -> Spectrum:
    """Eigenvalues of K and of the collapsed generator, lambda2, and the discrete radius.

    lambda2: the eigenvalue closest to the imaginary axis with |Re| > tol, where
    tol = 1e-9 max(1, ||K||_inf) (numerical zeros of a matrix with entries ~ 1/alpha).
    The discrete spectral radius of the non-consensus part is max |1 + alpha mu| over the
    nonzero eigenvalues mu of K (the eigenvalues of M(alpha) are exactly 1 + alpha mu), with
    alpha = alpha_0 (the constant alpha).
    """
    alpha = scenario.protocol.step.max_alpha
    coll = collapsed_generator(scenario, variant=variant)
    c_tol = 1e-9 * max(1.0, np.abs(coll).sum(axis=1).max())
    c_vals = _sorted(np.linalg.eigvals(coll))
    n_bar = scenario.n * (scenario.measurement.max_delay + 1)
    note = ''
    if n_bar <= MAX_DENSE:
        k = continuous_matrix(scenario, alpha, variant=variant)
        tol = 1e-9 * max(1.0, np.abs(k).sum(axis=1).max())
        vals = _sorted(np.linalg.eigvals(k))
    else:
        tol, vals = c_tol, c_vals
        note = (f'extended dimension {n_bar} > {MAX_DENSE}: spectrum of the collapsed n x n '
                'generator (delays averaged out)')
    lam2 = _lambda2(vals, tol)
    c_lam2 = _lambda2(c_vals, c_tol)
    nonzero = vals[np.abs(vals) > tol]
    radius = float(np.max(np.abs(1.0 + alpha * nonzero))) if nonzero.size else 0.0
    return {
        'dimension': int(vals.size),
        'eigenvalues': vals,
        'lambda2': lam2,
        'zero_eigenvalues': int(np.sum(np.abs(vals) <= tol)),
        'unstable_eigenvalues': int(np.sum(vals.real > tol)),
        'collapsed_eigenvalues': c_vals,
        'collapsed_lambda2': c_lam2,
        'alpha': alpha,
        'discrete_radius': radius,
        'note': note,
    }


def initial_loads(scenario: Scenario, *, arrivals: bool = True) -> np.ndarray:
    """x_0 = q_0 / p; with ``arrivals``, jobs of kind ``initial`` are in q_0 (expected work)."""
    p = np.asarray(scenario.agents.productivity, dtype=float)
    q = np.asarray(scenario.agents.initial_queue, dtype=float).copy()
    arr = scenario.arrivals
    if arrivals and arr.kind == 'initial':
        q += arr.count * arr.complexity_mean * _target_shares(scenario)
    return q / p


def _target_shares(scenario: Scenario) -> np.ndarray:
    """The fraction of new jobs each agent receives (targets picked uniformly)."""
    n = scenario.n
    targets = scenario.arrivals.targets
    if targets is None:
        return np.full(n, 1.0 / n)
    return np.bincount(np.asarray(targets), minlength=n) / len(targets)


def mean_arrivals(scenario: Scenario, ticks: int) -> np.ndarray:
    """Expected work arriving at each agent during tick t (t = 0..ticks-1), shape (ticks, n).

    ``stream``: a Poisson stream of rate 1 / mean_interarrival from time window[0] to
    window[1] + 1, capped (in expectation) at ``count`` jobs. ``initial`` jobs are not here:
    they are part of x_0 (``initial_loads``).
    """
    arr = scenario.arrivals
    out = np.zeros((ticks, scenario.n))
    if arr.kind != 'stream' or ticks == 0:
        return out
    start, stop = float(arr.window[0]), float(arr.window[1] + 1)
    edges = np.arange(ticks + 1, dtype=float)
    expected = np.clip(edges - start, 0.0, stop - start) / arr.mean_interarrival
    jobs = np.diff(np.minimum(expected, arr.count))
    return (jobs * arr.complexity_mean)[:, None] * _target_shares(scenario)[None, :]


def _null_vectors(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Right and left null vectors of a square matrix (one SVD) and the null dimension."""
    u, s, vh = np.linalg.svd(matrix)
    tol = 1e-9 * max(1.0, s[0])
    return vh[-1], u[:, -1], int(np.sum(s <= tol))


def consensus_values(scenario: Scenario, *, variant: Variant = 'protocol',
                     x0: np.ndarray | None = None) -> ConsensusValues:
    """x* candidates and the limit of the averaged discrete model (no service, no arrivals).

    - ``mean_x0``: the mean of the initial loads (average consensus; what the paper's T uses);
    - ``lemma``: z^T x_0 / z^T 1 with z the left null vector of the collapsed generator
      (eq. Nat_DiscConsValue); None when the null space is not one-dimensional;
    - ``work_conserving``: sum q_0 / sum p (the balanced load; the jobs-mode consensus);
    - ``limit``: lim Z_t of Z_{t+1} = M Z_t from Z_0 = [x_0, .., x_0], from the invariant
      y^T Z_t with y = [z, alpha sum_{m>=1} G_m^T z, .., alpha G_dmax^T z] (exact with
      delays); ``limit_is_consensus``: whether the right null vector of the generator is
      constant (then the limit is a consensus for every x_0).
    """
    p = np.asarray(scenario.agents.productivity, dtype=float)
    x0 = initial_loads(scenario) if x0 is None else np.asarray(x0, dtype=float)
    gen = generator_blocks(scenario, variant=variant)
    right, left, null_dim = _null_vectors(gen.sum(axis=0))
    out: ConsensusValues = {
        'mean_x0': float(x0.mean()),
        'work_conserving': float((p * x0).sum() / p.sum()),
        'null_dimension': null_dim,
        'lemma': None, 'limit': None, 'limit_is_consensus': None, 'left_eigenvector': None,
    }
    if null_dim != 1:
        return out
    z = left / left.sum() if abs(left.sum()) > 1e-12 else left
    out['left_eigenvector'] = z
    out['lemma'] = float(z @ x0 / z.sum())
    alpha = scenario.protocol.step.max_alpha
    tail = np.cumsum(gen[::-1, :, :], axis=0)[::-1]  # tail[k] = sum_{m >= k} G_m
    invariant = z @ x0 + sum(alpha * (z @ tail[k]) @ x0 for k in range(1, gen.shape[0]))
    weight = z @ right + sum(alpha * (z @ tail[k]) @ right for k in range(1, gen.shape[0]))
    limit = right * invariant / weight
    out['limit'] = limit
    # a consensus whatever x_0 is: the right null vector is constant
    out['limit_is_consensus'] = bool(np.ptp(right) <= 1e-6 * np.abs(right).max())
    return out


# -- time to consensus --------------------------------------------------------------------

def time_to_consensus(re_lambda2: float, x0: np.ndarray, x_star: float, eps: float, *,
                      quarter: bool = False) -> float:
    """T(eps) by NL_Teps in tau units; ``quarter``: T33-1's T(eps/4) (the 4 in the log).

    T = ln((n - 1) ||x_0 - x* 1||^2 / eps) / (2 |Re lambda2|), clipped at 0 (the start is
    already an eps-consensus when the log is negative).
    """
    if eps <= 0:
        raise ScenarioError(f'eps: {eps!r} is not allowed; expected a number > 0')
    x0 = np.asarray(x0, dtype=float)
    dist = float(np.sum((x0 - x_star) ** 2))
    arg = (x0.size - 1) * dist * (4.0 if quarter else 1.0) / eps
    if arg <= 1.0:
        return 0.0
    return math.log(arg) / (2.0 * abs(re_lambda2))


def ticks_for_tau(step: StepSize, tau: float) -> tuple[float | None, int | None]:
    """(tau / alpha for a constant step else None, the first tick t with tau_t >= tau).

    Decreasing steps a / (t + b): tau_t = a (psi(t + b) - psi(b)); None if beyond 10^15 ticks.
    """
    if tau <= 0:
        return (0.0 if step.kind == 'constant' else None), 0
    if step.kind == 'constant':
        exact = tau / step.alpha
        return exact, int(math.ceil(exact - 1e-9))

    from scipy import special

    def tau_at(t: float) -> float:
        return step.a * float(special.digamma(t + step.b) - special.digamma(step.b))

    hi = 1
    while tau_at(hi) < tau:
        hi *= 2
        if hi > 1e15:
            return None, None
    lo = hi // 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if tau_at(mid) >= tau:
            hi = mid
        else:
            lo = mid
    return None, (hi if tau_at(lo) < tau else lo)


# -- conditions -----------------------------------------------------------------------------

def step_condition(scenario: Scenario, *, variant: Variant = 'protocol') -> StepCondition:
    """alpha < 1 / d_max with d_max = max_i sum_j a_max^{ij} (eq. Nat_dmax, all delay columns).

    Also the same test with the generator's own diagonal (``generator_d_max`` = max_i
    |G_0[i, i]|: for dmax = 0, alpha below its inverse makes I + alpha G_0 nonnegative).
    """
    alpha = scenario.protocol.step.max_alpha
    d_max = float(a_max(scenario, variant=variant).sum(axis=1).max())
    g_max = float(np.abs(np.diag(generator_blocks(scenario, variant=variant)[0])).max())
    return {
        'alpha': alpha,
        'd_max': d_max,
        'bound': 1.0 / d_max if d_max > 0 else math.inf,
        'holds': bool(alpha * d_max < 1.0),
        'generator_d_max': g_max,
        'generator_bound': 1.0 / g_max if g_max > 0 else math.inf,
        'generator_holds': bool(alpha * g_max < 1.0),
    }


def a3_check(scenario: Scenario) -> A3Check:
    """A3: (N, E_max) has a spanning tree and every E_max link has a nonzero A_max entry.

    A spanning tree exists iff exactly one strongly connected component has no link coming
    in from outside; its smallest agent is reported as the root (every agent is reachable
    from it following source -> target).
    """
    from scipy import sparse
    from scipy.sparse import csgraph

    prob = link_probabilities(scenario)
    adj = sparse.csr_matrix((prob.T > 0).astype(np.int8))  # adj[j, i]: link j -> i
    count, labels = csgraph.connected_components(adj, directed=True, connection='strong')
    src, dst = adj.nonzero()
    entered = np.zeros(count, dtype=bool)
    entered[labels[dst[labels[src] != labels[dst]]]] = True
    sources = np.flatnonzero(~entered)
    root = None
    if sources.size == 1:
        root = int(np.flatnonzero(labels == sources[0]).min())
        reached = csgraph.breadth_first_order(adj, root, directed=True,
                                              return_predecessors=False)
        if reached.size != scenario.n:  # cannot happen; kept as a guard
            root = None
    blocks = delay_blocks(scenario, variant='protocol')
    links = prob > 0
    zero_links = int(np.sum(links & ~(blocks > 0).any(axis=0)))
    return {
        'spanning_tree': root is not None,
        'root': root,
        'source_components': int(sources.size),
        'links': int(links.sum()),
        'links_without_entry': zero_links,
        'holds': root is not None and zero_links == 0,
    }


# -- averaged trajectories ------------------------------------------------------------------

def averaged_trajectory(scenario: Scenario, ticks: int | None = None, *,
                        kind: TrajectoryKind = 'discrete', variant: Variant = 'protocol',
                        service: bool = True, arrivals: bool = True,
                        method: str = 'RK45') -> np.ndarray:
    """The loads of the averaged model at ticks 0..ticks, shape (ticks + 1, n).

    ``discrete``: Z_{t+1} = U Z_t + alpha_t G Z_t (eq. Nat_10_Zt) with the scenario's step
    schedule; Z_0 = X_0 = [x_0, .., x_0] (x_t = x_0 for t < 0, not the paper's 0: loads are
    not 0 before the start). ``ode``: dZ/dtau = K Z (eq. e2 on the extended state, K with
    the current alpha_t in the shift rows) by scipy's solve_ivp, sampled at tau_t. The
    discrete model of a large fluid scenario applies G without dense matrices
    (``_FluidGenerator``, from STRUCTURED_MIN_N agents: equal within 1e-9 relative).

    ``service``: each agent serves p_i per tick, so its load drops by 1 per tick (the -1 of
    Nat_12; 1 / alpha_t per unit tau in the ODE) and loads are clipped at 0:
    x_{t+1} = max(x_t + u_t + z_t / p - 1, 0). ``arrivals``: the expected new work
    (``mean_arrivals``; ``initial`` jobs are in x_0) is added as a drift; False ignores new
    jobs entirely (also initial ones).
    """
    if kind not in KINDS:
        raise ScenarioError(f'kind: {kind!r} is not allowed; expected one of {", ".join(KINDS)}')
    _check_variant(variant)
    ticks = scenario.ticks if ticks is None else ticks
    if isinstance(ticks, bool) or not isinstance(ticks, (int, np.integer)) or ticks < 0:
        raise ScenarioError(f'ticks: {ticks!r} is not allowed; expected an integer >= 0')
    ticks = int(ticks)
    n, dmax = scenario.n, scenario.measurement.max_delay
    p = np.asarray(scenario.agents.productivity, dtype=float)
    x0 = initial_loads(scenario, arrivals=arrivals)
    alphas = np.asarray(scenario.protocol.step.at(np.arange(ticks)), dtype=float)
    drift = (mean_arrivals(scenario, ticks) / p[None, :] if arrivals
             else np.zeros((ticks, n))) - (1.0 if service else 0.0)
    out = np.empty((ticks + 1, n))
    out[0] = x0
    z = np.tile(x0, dmax + 1)
    if kind == 'discrete':
        generator = _generator(scenario, variant)
        for t in range(ticks):
            x = z[:n] + alphas[t] * generator(z) + drift[t]
            if service:
                x = np.maximum(x, 0.0)
            z = np.concatenate([x, z[:n * dmax]])
            out[t + 1] = x
        return out
    taus = scenario.protocol.step.tau(ticks)
    if ticks == 0:
        return out
    row = _first_row(scenario, variant)

    def rhs(tau: float, state: np.ndarray) -> np.ndarray:
        t = min(max(int(np.searchsorted(taus, tau, side='right')) - 1, 0), ticks - 1)
        d = np.empty_like(state)
        d[:n] = row @ state + drift[t] / alphas[t]
        if service:
            d[:n] = np.where((state[:n] <= 0.0) & (d[:n] < 0.0), 0.0, d[:n])
        if dmax:
            d[n:] = (state[:-n] - state[n:]) / alphas[t]
        return d

    from scipy import integrate

    scale = max(1.0, float(np.abs(x0).max()))
    sol = integrate.solve_ivp(rhs, (0.0, float(taus[-1])), z, method=method, t_eval=taus,
                              rtol=1e-8, atol=1e-9 * scale, max_step=float(alphas.min()))
    if not sol.success:
        raise RuntimeError(f'averaged_trajectory: the ODE solver failed ({sol.message})')
    out[:] = sol.y[:n].T
    if service:
        np.maximum(out, 0.0, out=out)
    return out


# -- everything at once ----------------------------------------------------------------------

def _complex_pair(value: complex | None) -> list[float] | None:
    return None if value is None else [_clean(value.real), _clean(value.imag)]


def _finite(value: float) -> float | None:
    """``value``, or None when it is infinite (JSON has no inf)."""
    return value if math.isfinite(value) else None


def _tau_ticks(step: StepSize, tau: float) -> tuple[float, float | None, int | None]:
    """(tau, tau / alpha, the first tick with tau_t >= tau): a T in tau units and in ticks."""
    exact, first = ticks_for_tau(step, tau)
    return tau, exact, first


def _consensus_time(step: StepSize, lam2: complex | None, x0: np.ndarray, eps: float,
                    name: XStarName, star: float | None) -> ConsensusTime:
    """T(eps) and T33's T(eps / 4) for one x*; all None without lambda2 or without x*."""
    t: tuple[float | None, float | None, int | None] = (None, None, None)
    t33 = t
    if lam2 is not None and star is not None:
        t = _tau_ticks(step, time_to_consensus(lam2.real, x0, star, eps))
        t33 = _tau_ticks(step, time_to_consensus(lam2.real, x0, star, eps, quarter=True))
    return {'eps': float(eps), 'x_star': name, 'x_star_value': star,
            'T_tau': t[0], 'T_ticks': t[1], 'T_first_tick': t[2],
            'T33_tau': t33[0], 'T33_ticks': t33[1], 'T33_first_tick': t33[2]}


def _step_report(cond: StepCondition) -> StepConditionReport:
    """The step condition for JSON: infinite bounds become None."""
    return {'alpha': _finite(cond['alpha']), 'd_max': _finite(cond['d_max']),
            'bound': _finite(cond['bound']), 'holds': cond['holds'],
            'generator_d_max': _finite(cond['generator_d_max']),
            'generator_bound': _finite(cond['generator_bound']),
            'generator_holds': cond['generator_holds']}


def _variant_report(scenario: Scenario, variant: Variant, eps: tuple[float, ...],
                    x0: np.ndarray) -> VariantReport:
    """One variant's numbers: spectrum, x* candidates, T(eps) per eps and x*, step condition."""
    spec = spectrum(scenario, variant=variant)
    cons = consensus_values(scenario, variant=variant, x0=x0)
    coll = collapsed_generator(scenario, variant=variant)
    p = np.asarray(scenario.agents.productivity, dtype=float)
    scale = max(1.0, float(np.abs(coll).max()))
    lam2 = spec['lambda2']
    # the x* the paper's T uses (printed: mean x0) and the one the Lemma gives
    stars: dict[XStarName, float | None] = {
        'mean_x0': cons['mean_x0'], 'lemma': cons['lemma'],
        'work_conserving': cons['work_conserving']}
    times = [_consensus_time(scenario.protocol.step, lam2, x0, e, name, star)
             for e in eps for name, star in stars.items()]
    limit = cons['limit']
    return {
        'generator': ('printed R: off-diagonal P b (b = p_j / p_i), diagonal -sum_j P'
                      if variant == 'printed' else
                      'jobs flows (conserve sum p x)' if scenario.protocol.mode == 'jobs'
                      else 'Laplacian of A_max (fluid Nat_12)'),
        'dimension': spec['dimension'],
        'eigenvalues': _pairs(spec['eigenvalues']),
        'lambda2': _complex_pair(lam2),
        'abs_re_lambda2': None if lam2 is None else abs(lam2.real),
        'zero_eigenvalues': spec['zero_eigenvalues'],
        'unstable_eigenvalues': spec['unstable_eigenvalues'],
        'collapsed': {
            'eigenvalues': _pairs(spec['collapsed_eigenvalues']),
            'lambda2': _complex_pair(spec['collapsed_lambda2']),
        },
        'discrete': {'alpha': spec['alpha'], 'spectral_radius': spec['discrete_radius'],
                     'converges': bool(spec['discrete_radius'] < 1.0)},
        'x_star': {
            'mean_x0': cons['mean_x0'],
            'lemma': cons['lemma'],
            'work_conserving': cons['work_conserving'],
            'null_dimension': cons['null_dimension'],
            'limit': None if limit is None else [float(v) for v in limit],
            'limit_is_consensus': cons['limit_is_consensus'],
        },
        'conserves_work': bool(np.abs(p @ coll).max() <= 1e-9 * scale * p.max()),
        'consensus_is_equilibrium': bool(np.abs(coll.sum(axis=1)).max() <= 1e-9 * scale),
        'T': times,
        'step_condition': _step_report(step_condition(scenario, variant=variant)),
        'note': spec['note'],
    }


def analyse(scenario: Scenario, eps: tuple[float, ...] | list[float] = (0.1, 1.0), *,
            variants: tuple[Variant, ...] = VARIANTS) -> TheoryReport:
    """Everything above for the scenario and each variant, as a JSON-serialisable dict."""
    eps = tuple(float(e) for e in eps)
    for e in eps:
        if not (math.isfinite(e) and e > 0):
            raise ScenarioError(f'eps: {e!r} is not allowed; expected numbers > 0')
    for v in variants:
        _check_variant(v)
    x0 = initial_loads(scenario)
    step = scenario.protocol.step
    return {
        'scenario': scenario.name,
        'n': scenario.n,
        'max_delay': scenario.measurement.max_delay,
        'delay_probabilities': list(scenario.measurement.delay_probabilities),
        'weights': scenario.protocol.weights,
        'mode': scenario.protocol.mode,
        'step': {'kind': step.kind, 'alpha': step.alpha, 'a': step.a, 'b': step.b,
                 'max_alpha': step.max_alpha},
        'eps': list(eps),
        'initial_loads': [float(v) for v in x0],
        'a3': a3_check(scenario),
        'variants': {v: _variant_report(scenario, v, eps, x0) for v in variants},
        'paper_six_node': {
            'eigenvalues': PAPER_SIX_NODE['eigenvalues'],
            'abs_re_lambda2': PAPER_SIX_NODE['abs_re_lambda2'],
            'T': {str(k): v for k, v in PAPER_SIX_NODE['T'].items()},
        },
    }
