"""Discrete jobs for the simulator's ``jobs`` mode: FIFO queues, service, transfers, ledger.

Pure numpy, no internal randomness: the same calls give the same results.

Model. ``n`` agents each hold a first-in-first-out queue of jobs. A job has a unique int64
id, a complexity (work units, > 0) and an arrival tick. The head job of a queue is *in
service*: it may be partly served and carries its remaining work over to the next tick.

- ``add`` appends jobs to the tails of the given agents' queues, in the given order.
- ``serve`` lets every agent i do ``p[i]`` work units from its head, finishing as many
  jobs as that allows; capacity left when the queue empties is lost.
- ``transfer`` (``take`` then ``deliver``) moves whole jobs from the tail of a source's
  queue to the tail of a target's: per link, greedily the tail jobs while their cumulative
  complexity stays <= the link's amount. The head job (in service) never moves, so a
  moved job always has its full complexity left.
- Stochastic rounding (``round_up``). The greedy rule alone moves less than the amount on
  average, much less when amounts are small against the complexities (a big tail job
  blocks the link: with Exp(1) jobs and amount 0.3 it moves about 0.04 on average).
  With ``round_up`` (one uniform u_k in [0, 1) per link, drawn by the caller, so the
  engine stays free of randomness) link k, after the jobs that fit, also takes the next
  tail job (complexity c, if it may move) when u_k < r / c, r = amount - work taken. Then
  E[work moved] = amount whenever the source has enough movable jobs (unbiased rounding),
  and a link moves less than amount + one job's complexity.
- ``release`` lets taken jobs leave the engine (one agent's engine in a node sends them to
  another process); they are *departed*.
- ``ledger`` and ``check`` account for every job: each job that arrived is in exactly one
  queue, in flight (taken, not yet delivered), departed or completed; work in queues + in
  flight + departed + work served == work arrived.

Storage. Job attributes live in global numpy arrays indexed by an internal *slot* (the
order of arrival); each queue is a doubly linked list through ``next``/``prev`` slot
arrays, with ``head``/``tail``/``count``/``work`` per agent. add, serve, take and deliver are
vectorised over agents (``serve``: one round per job finished by the busiest agent; ``take``:
one step per link or job taken at the busiest source); none loops in Python over jobs or links.
Memory is about 70 bytes per job.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

__all__ = ['JobQueues', 'Served', 'Moved', 'Ledger', 'JobTable', 'ConservationError']

_NO_TICK = np.iinfo(np.int64).min
_I64 = np.int64


class ConservationError(RuntimeError):
    """Raised by ``JobQueues.check`` when a job is lost or duplicated or work is unbalanced."""


@dataclass(frozen=True)
class Served:
    """What one ``serve`` call did: jobs completed (by agent, FIFO within an agent), work."""

    job_ids: np.ndarray   # int64 (m,): ids of the jobs completed, sorted by agent, FIFO
    agents: np.ndarray    # int64 (m,): the agent that completed each of them
    work: np.ndarray      # float64 (n,): work served per agent (<= p; less when it ran dry)
    counts: np.ndarray    # int64 (n,): jobs completed per agent


@dataclass
class Moved:
    """Jobs taken from sources per link (``take``), and where they went (``deliver``).

    Link k's jobs are ``job_ids[offsets[k]:offsets[k + 1]]``, oldest first (the order they
    had in the source queue, and the order they join the target's tail).
    """

    sources: np.ndarray   # int64 (L,)
    count: np.ndarray     # int64 (L,): jobs taken per link
    work: np.ndarray      # float64 (L,): work taken per link (sum of complexities)
    offsets: np.ndarray   # int64 (L + 1,)
    job_ids: np.ndarray   # int64 (m,)
    complexities: np.ndarray   # float64 (m,)
    arrival_ticks: np.ndarray  # int64 (m,)
    targets: np.ndarray | None = None  # set by ``deliver``
    _slots: np.ndarray = field(default_factory=lambda: np.zeros(0, _I64), repr=False)

    @property
    def total_count(self) -> int:
        """Jobs taken over all links."""
        return int(self.job_ids.size)

    @property
    def total_work(self) -> float:
        """Work taken over all links."""
        return float(self.work.sum())


@dataclass(frozen=True)
class Ledger:
    """Totals over all agents: jobs and work arrived, queued, in flight, departed, done."""

    arrived_count: int
    arrived_work: float
    queued_count: int
    queued_work: float       # remaining work (a partly served head counts what is left)
    in_flight_count: int
    in_flight_work: float
    departed_count: int      # released to another engine (``release``)
    departed_work: float
    completed_count: int
    completed_work: float    # complexities of the jobs completed
    served_work: float       # all work done, including the partial service of heads
    moved_count: int         # jobs taken over all transfers so far
    moved_work: float

    @property
    def work_balance(self) -> float:
        """arrived - (queued + in flight + departed + served): 0 up to rounding."""
        return self.arrived_work - (self.queued_work + self.in_flight_work
                                    + self.departed_work + self.served_work)


@dataclass(frozen=True)
class JobTable:
    """Attributes of every job that arrived, in arrival (slot) order; completion -1 if not."""

    job_ids: np.ndarray
    complexities: np.ndarray
    arrival_ticks: np.ndarray
    completion_ticks: np.ndarray

    @property
    def completed(self) -> np.ndarray:
        """Mask of the jobs completed."""
        return self.completion_ticks >= 0

    def sojourn_times(self) -> np.ndarray:
        """completion - arrival (ticks) of the jobs completed, in slot order."""
        m = self.completed
        return self.completion_ticks[m] - self.arrival_ticks[m]


def _as_1d(x: object, dtype: npt.DTypeLike, name: str) -> np.ndarray:
    a: np.ndarray = np.asarray(x, dtype=dtype)
    if a.ndim == 0:
        a = a.reshape(1)
    if a.ndim != 1:
        raise ValueError(f'{name}: expected a 1-d array, got shape {a.shape}')
    return a


def _distinct(ids: np.ndarray) -> bool:
    """Whether the ids are pairwise distinct (one sort; none if already increasing)."""
    if ids.size < 2 or np.all(ids[1:] > ids[:-1]):
        return True
    s = np.sort(ids)
    return bool(np.all(s[1:] != s[:-1]))


@dataclass
class _TailScan:
    """The jobs ``JobQueues.take`` selected, step by step, before it unlinks them."""

    links: list[np.ndarray] = field(default_factory=list)  # the link taking each job
    slots: list[np.ndarray] = field(default_factory=list)  # the job's slot
    steps: list[np.ndarray] = field(default_factory=list)  # the step (later: older job)
    ended_src: list[np.ndarray] = field(default_factory=list)  # sources done scanning
    ended_cursor: list[np.ndarray] = field(default_factory=list)  # their new tails


class _QueueWalk:
    """``JobQueues.check``'s walk of the queues from their heads along ``next``.

    Keeps the slots met and their agents, counts the prev pointers that disagree, and notes
    a broken list (a cycle, a next pointer past the ``k`` jobs arrived, a tail that does
    not end its list) in ``errors``; ``broken`` stops the walk.
    """

    def __init__(self, k: int, nxt: np.ndarray, prv: np.ndarray, tail: np.ndarray,
                 errors: list[str]) -> None:
        self.k, self.nxt, self.prv, self.tail = k, nxt, prv, tail
        self.errors = errors
        self.slots: list[np.ndarray] = []
        self.agents: list[np.ndarray] = []
        self.walked = 0
        self.heads_bad = 0
        self.broken = False

    def in_step(self, cur: np.ndarray, agents: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All queues one job per numpy step while more than 4 are left.

        ``cur``: each queue's current slot (its head at first). Returns the queues left
        (current slots, agents, the slots before them) for ``one_by_one``.
        """
        nxt, prv, k = self.nxt, self.prv, self.k
        back = np.full(cur.size, -1, _I64)
        while cur.size > 4:
            if np.any(prv[cur] != back):
                self.heads_bad += 1
            self.slots.append(cur)
            self.agents.append(agents)
            self.walked += cur.size
            if self.walked > k:
                self.errors.append('a queue has a cycle')
                self.broken = True
                break
            nx = nxt[cur]
            end = nx < 0
            if end.any() and np.any(self.tail[agents[end]] != cur[end]):
                self.errors.append('a tail does not end its list')
            live = ~end
            if np.any(nx[live] >= k):
                self.errors.append('a next pointer points past the jobs arrived')
                self.broken = True
                break
            back = cur[live]
            cur = nx[live]
            agents = agents[live]
        return cur, agents, back

    def one_by_one(self, cur: np.ndarray, agents: np.ndarray, back: np.ndarray) -> None:
        """The last few (long) queues in plain Python, one job at a time."""
        k = self.k
        nl = self.nxt[:k].tolist()
        pl = self.prv[:k].tolist()
        tails = self.tail.tolist()
        for ag, c, b in zip(agents.tolist(), cur.tolist(), back.tolist()):
            out = []
            while not self.broken:
                if pl[c] != b:
                    self.heads_bad += 1
                out.append(c)
                self.walked += 1
                if self.walked > k:
                    self.errors.append('a queue has a cycle')
                    self.broken = True
                nx = nl[c]
                if nx < 0:
                    if tails[ag] != c:
                        self.errors.append('a tail does not end its list')
                    break
                if nx >= k:
                    self.errors.append('a next pointer points past the jobs arrived')
                    self.broken = True
                b, c = c, nx
            self.slots.append(np.asarray(out, _I64))
            self.agents.append(np.full(len(out), ag, _I64))
            if self.broken:
                break


class JobQueues:
    """The FIFO job queues of ``n`` agents, with vectorised arrival, service and transfer."""

    def __init__(self, n: int, capacity: int = 1024) -> None:
        if n < 1:
            raise ValueError(f'n: expected >= 1 agents, got {n}')
        self.n = int(n)
        self._size = 0                         # slots used (= jobs arrived)
        cap = max(int(capacity), 16)
        self._ids = np.zeros(cap, _I64)
        self._cx = np.zeros(cap)               # complexity
        self._rem = np.zeros(cap)              # remaining work (0 once completed)
        self._arr = np.zeros(cap, _I64)        # arrival tick
        self._done = np.full(cap, -1, _I64)    # completion tick
        self._next = np.full(cap, -1, _I64)
        self._prev = np.full(cap, -1, _I64)
        self._mv = np.full(cap, _NO_TICK, _I64)  # tick of the last move
        self._fly = np.zeros(cap, bool)        # taken, not delivered
        self._gone = np.zeros(cap, bool)       # taken and released to elsewhere
        self._head = np.full(n, -1, _I64)
        self._tail = np.full(n, -1, _I64)
        self._count = np.zeros(n, _I64)
        self._work = np.zeros(n)
        self._max_id = _NO_TICK
        # cumulative, per agent
        self.arrived_count = np.zeros(n, _I64)
        self.arrived_work = np.zeros(n)
        self.completed_count = np.zeros(n, _I64)
        self.completed_work = np.zeros(n)
        self.served_work = np.zeros(n)
        self.sent_count = np.zeros(n, _I64)
        self.sent_work = np.zeros(n)
        self.received_count = np.zeros(n, _I64)
        self.received_work = np.zeros(n)
        self._fly_count = 0
        self._fly_work = 0.0
        self._gone_count = 0
        self._gone_work = 0.0
        self._last_done = -1

    # ------------------------------------------------------------------ storage

    def reserve(self, capacity: int) -> None:
        """Make room for ``capacity`` jobs in total, so that later adds do not reallocate."""
        cap = self._ids.size
        if capacity <= cap:
            return
        for name, fill in (('_ids', 0), ('_cx', 0.0), ('_rem', 0.0), ('_arr', 0),
                           ('_done', -1), ('_next', -1), ('_prev', -1), ('_mv', _NO_TICK),
                           ('_fly', False), ('_gone', False)):
            old = getattr(self, name)
            new = np.full(capacity, fill, old.dtype)
            new[:cap] = old
            setattr(self, name, new)

    def _append(self, agents: np.ndarray, slots: np.ndarray) -> None:
        """Link ``slots`` to the tails of ``agents`` (per slot), in the given order."""
        m = slots.size
        if m == 0:
            return
        order = np.argsort(agents, kind='stable')
        a = agents[order]
        s = slots[order]
        first = np.empty(m, bool)
        first[0] = True
        np.not_equal(a[1:], a[:-1], out=first[1:])
        last = np.empty(m, bool)
        last[-1] = True
        last[:-1] = first[1:]
        ga = a[first]
        gf = s[first]
        old_tail = self._tail[ga]
        prv = np.empty(m, _I64)
        prv[1:] = s[:-1]
        prv[first] = old_tail
        nxt = np.empty(m, _I64)
        nxt[:-1] = s[1:]
        nxt[last] = -1
        self._prev[s] = prv
        self._next[s] = nxt
        has = old_tail >= 0
        self._next[old_tail[has]] = gf[has]
        self._head[ga[~has]] = gf[~has]
        self._tail[a[last]] = s[last]
        self._count += np.bincount(agents, minlength=self.n)
        self._work += np.bincount(agents, weights=self._rem[slots], minlength=self.n)

    def _agents(self, agents: object, name: str = 'agents') -> np.ndarray:
        a = _as_1d(agents, _I64, name)
        if a.size and (a.min() < 0 or a.max() >= self.n):
            raise ValueError(f'{name}: agent indices must be in [0, {self.n})')
        return a

    # ------------------------------------------------------------------ operations

    def add(self, agents: object, job_ids: object, complexities: object,
            arrival_ticks: object) -> None:
        """Append new jobs to the tails of ``agents[k]``'s queues, in the order given.

        ``job_ids`` must be new (checked against the batch and, unless all exceed every id
        seen so far, against all jobs so far); ``complexities`` > 0 and finite;
        ``arrival_ticks`` is an int or one tick per job.
        """
        a = self._agents(agents)
        ids = _as_1d(job_ids, _I64, 'job_ids')
        cx = _as_1d(complexities, float, 'complexities')
        m = a.size
        if ids.size != m or cx.size != m:
            raise ValueError(f'add: agents, job_ids and complexities differ in length '
                             f'({m}, {ids.size}, {cx.size})')
        arr = np.broadcast_to(np.asarray(arrival_ticks, _I64), (m,))
        if m == 0:
            return
        if not np.all(np.isfinite(cx) & (cx > 0)):
            raise ValueError('complexities: every job needs a finite complexity > 0')
        if not _distinct(ids):
            raise ValueError('job_ids: duplicate ids within the batch')
        if ids.min() <= self._max_id and np.isin(ids, self._ids[:self._size]).any():
            raise ValueError('job_ids: some ids already arrived')
        start = self._size
        need = start + m
        if need > self._ids.size:
            self.reserve(max(need, 2 * self._ids.size))
        sl = np.arange(start, need, dtype=_I64)
        self._ids[sl] = ids
        self._cx[sl] = cx
        self._rem[sl] = cx
        self._arr[sl] = arr
        self._size = need
        self._max_id = max(self._max_id, int(ids.max()))
        self._append(a, sl)
        self.arrived_count += np.bincount(a, minlength=self.n)
        self.arrived_work += np.bincount(a, weights=cx, minlength=self.n)

    def serve(self, p: object, tick: int) -> Served:
        """Let agent i do ``p[i]`` >= 0 work units this tick from its head, in FIFO order.

        Jobs finished get completion tick ``tick``. A partly served head keeps its remaining
        work; capacity left when a queue runs dry is lost.
        """
        n = self.n
        cap = _as_1d(p, float, 'p').copy()
        if cap.size != n:
            raise ValueError(f'p: expected {n} productivities, got {cap.size}')
        if not np.all(np.isfinite(cap) & (cap >= 0)):
            raise ValueError('p: productivities must be finite and >= 0')
        served = np.zeros(n)
        head, nxt, rem = self._head, self._next, self._rem
        act = np.flatnonzero((cap > 0) & (head >= 0))
        done_slots: list[np.ndarray] = []
        done_agents: list[np.ndarray] = []
        while act.size:
            h = head[act]
            r = rem[h]
            c = cap[act]
            fin = r <= c
            part = ~fin
            if part.any():
                pa = act[part]
                ph = h[part]
                pc = c[part]
                rem[ph] -= pc
                served[pa] += pc
                cap[pa] = 0.0
            if not fin.any():
                break
            fa = act[fin]
            fh = h[fin]
            fr = r[fin]
            cap[fa] -= fr
            served[fa] += fr
            rem[fh] = 0.0
            nh = nxt[fh]
            head[fa] = nh
            more = nh >= 0
            self._prev[nh[more]] = -1
            self._tail[fa[~more]] = -1
            nxt[fh] = -1
            done_slots.append(fh)
            done_agents.append(fa)
            act = fa[more & (cap[fa] > 0)]
        if done_slots:
            ds = np.concatenate(done_slots)
            da = np.concatenate(done_agents)
            o = np.argsort(da, kind='stable')
            ds = ds[o]
            da = da[o]
            self._done[ds] = tick
            counts = np.bincount(da, minlength=n)
            self._count -= counts
            self.completed_count += counts
            self.completed_work += np.bincount(da, weights=self._cx[ds], minlength=n)
            self._last_done = max(self._last_done, int(tick))
            ids = self._ids[ds]
        else:
            da = np.zeros(0, _I64)
            ids = np.zeros(0, _I64)
            counts = np.zeros(n, _I64)
        self._work -= served
        self._work[self._count == 0] = 0.0
        self.served_work += served
        return Served(ids, da, served, counts)

    def take(self, sources: object, amounts: object, tick: int | None = None, *,
             round_up: np.ndarray | None = None) -> Moved:
        """Remove whole tail jobs per link, for ``deliver``: greedily while sum <= amount.

        Links are processed in index order; links from the same source take consecutive
        blocks from its tail (the first link the newest jobs). The head job never moves; a
        link stops at the first job that does not fit. With ``tick``, jobs already moved in
        that tick do not move again (they stop the scan). The jobs are *in flight* until
        ``deliver``.

        ``round_up``: optional uniforms in [0, 1), one per link (the caller draws them).
        Link k then also takes the first job that did not fit, of complexity c, when it may
        move (not the head, not moved this tick) and ``round_up[k] < r / c`` with r the
        amount left after the jobs that fit; the next link from that source goes on behind
        it. The expected work moved is then the amount while movable jobs last.
        """
        src, amt, ru = self._take_args(sources, amounts, round_up)
        nl = src.size
        scan = _TailScan()
        if nl:
            self._scan_tails(scan, src, amt, ru, tick)
        if not scan.slots:
            z = np.zeros(0, _I64)
            return Moved(src, np.zeros(nl, _I64), np.zeros(nl), np.zeros(nl + 1, _I64), z,
                         np.zeros(0), z.copy(), _slots=z.copy())
        return self._detach(src, scan, tick)

    def _take_args(self, sources: object, amounts: object, round_up: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``take``'s arguments checked: (sources, amounts, round_up or None)."""
        src = self._agents(sources, 'sources')
        amt = _as_1d(amounts, float, 'amounts')
        nl = src.size
        if amt.size != nl:
            raise ValueError(f'take: {nl} sources but {amt.size} amounts')
        if nl and not np.all(amt >= 0):   # also rejects NaN
            raise ValueError('amounts: expected >= 0 (orient negative flows by swapping)')
        if round_up is None:
            return src, amt, None
        ru = np.asarray(round_up, dtype=float)
        if ru.shape != (nl,):
            raise ValueError(f'round_up: expected shape ({nl},) (one uniform per link), '
                             f'got {ru.shape}')
        if nl and not np.all((ru >= 0) & (ru < 1)):   # also rejects NaN and inf
            raise ValueError('round_up: expected finite uniforms in [0, 1)')
        return src, amt, ru

    def _scan_tails(self, scan: _TailScan, src: np.ndarray, amt: np.ndarray,
                    ru: np.ndarray | None, tick: int | None) -> None:
        """Select the jobs ``take`` moves, into ``scan``; the queues are not changed yet.

        The links are grouped by source (stable, so in index order within a source); each
        step every live group looks at its cursor job (from the tail towards the head):
        it is taken if it fits the current link's budget (or is rounded up), otherwise the
        group goes on to its next link; a group ends at the head, a job moved this tick, or
        when its links run out, and its cursor becomes the source's new tail.
        """
        nl = src.size
        order = np.argsort(src, kind='stable')
        ss = src[order]
        start = np.empty(nl, bool)
        start[0] = True
        np.not_equal(ss[1:], ss[:-1], out=start[1:])
        g_ptr = np.flatnonzero(start)
        g_end = np.append(g_ptr[1:], nl)
        g_src = ss[g_ptr]
        ok = self._count[g_src] >= 2
        g_ptr, g_end, g_src = g_ptr[ok], g_end[ok], g_src[ok]
        amt_sorted = amt[order]
        ru_sorted = None if ru is None else ru[order]
        budget = amt_sorted[g_ptr]
        cursor = self._tail[g_src]
        hd = self._head[g_src]
        cx, prev, mv = self._cx, self._prev, self._mv
        step = 0
        while g_ptr.size:
            cur = cursor
            c = cx[cur]
            movable = cur != hd
            if tick is not None:
                movable &= mv[cur] != tick
            fit = movable & (c <= budget)
            adv = ~fit                 # this link is done: go on to the next one
            take = fit
            if ru_sorted is not None:  # take the job that does not fit w.p. budget / c
                cand = np.flatnonzero(movable & adv)
                if cand.size:
                    up = cand[ru_sorted[g_ptr[cand]] < budget[cand] / c[cand]]
                    if up.size:
                        take = fit.copy()
                        take[up] = True
            if take.any():
                ti = np.flatnonzero(take)
                tc = cur[ti]
                scan.links.append(order[g_ptr[ti]])
                scan.slots.append(tc)
                scan.steps.append(np.full(ti.size, step, _I64))
                budget[ti] -= c[ti]
                cursor[ti] = prev[tc]
            g_ptr[adv] += 1
            dead = adv & (~movable | (g_ptr >= g_end))
            nxt_link = adv & ~dead
            budget[nxt_link] = amt_sorted[g_ptr[nxt_link]]
            if dead.any():
                scan.ended_src.append(g_src[dead])
                scan.ended_cursor.append(cursor[dead])
                live = ~dead
                g_ptr, g_end, g_src = g_ptr[live], g_end[live], g_src[live]
                budget, cursor, hd = budget[live], cursor[live], hd[live]
            step += 1

    def _detach(self, src: np.ndarray, scan: _TailScan, tick: int | None) -> Moved:
        """Unlink the jobs ``scan`` selected from their queues: they are in flight now."""
        nl = src.size
        links = np.concatenate(scan.links)
        slots = np.concatenate(scan.slots)
        steps = np.concatenate(scan.steps)
        o = np.lexsort((-steps, links))     # by link, oldest job first
        links = links[o]
        slots = slots[o]
        w = self._cx[slots]
        count = np.bincount(links, minlength=nl)
        # (np.ndarray: numpy's stub types a weighted bincount as integers; it is float64)
        work: np.ndarray = np.bincount(links, weights=w, minlength=nl)
        fs = np.concatenate(scan.ended_src)
        fc = np.concatenate(scan.ended_cursor)
        self._tail[fs] = fc
        self._next[fc] = -1
        js = src[links]
        c_src = np.bincount(js, minlength=self.n)
        w_src = np.bincount(js, weights=w, minlength=self.n)
        self._count -= c_src
        self._work -= w_src
        self.sent_count += c_src
        self.sent_work += w_src
        self._fly[slots] = True
        self._next[slots] = -1
        self._prev[slots] = -1
        if tick is not None:
            self._mv[slots] = tick
        self._fly_count += slots.size
        self._fly_work += float(w.sum())
        offsets = np.zeros(nl + 1, _I64)
        np.cumsum(count, out=offsets[1:])
        return Moved(src, count, work, offsets, self._ids[slots], w, self._arr[slots],
                     _slots=slots)

    def deliver(self, moved: Moved, targets: object) -> None:
        """Append the jobs of ``moved`` to the tails of ``targets[k]`` (per link), link order."""
        tgt = self._agents(targets, 'targets')
        if tgt.size != moved.sources.size:
            raise ValueError(f'deliver: {moved.sources.size} links but {tgt.size} targets')
        if moved.targets is not None:
            raise ValueError('deliver: these jobs were already delivered or released')
        slots = moved._slots
        if slots.size and not self._fly[slots].all():
            raise ValueError('deliver: some jobs are not in flight')
        moved.targets = tgt
        if slots.size == 0:
            return
        per_job = np.repeat(tgt, moved.count)
        self._fly[slots] = False
        self._append(per_job, slots)
        self.received_count += np.bincount(per_job, minlength=self.n)
        self.received_work += np.bincount(per_job, weights=moved.complexities, minlength=self.n)
        self._fly_count -= slots.size
        self._fly_work -= float(moved.complexities.sum())
        if self._fly_count == 0:
            self._fly_work = 0.0

    def release(self, moved: Moved) -> None:
        """Let the jobs of ``moved`` leave this engine (sent to another process); no target.

        They count as *departed* in the ledger from then on. For one agent's engine in a
        node: ``take`` what a transfer carries, ``release`` it once acknowledged (or
        ``deliver`` it back to the source if the transfer failed).
        """
        if moved.targets is not None:
            raise ValueError('release: these jobs were already delivered or released')
        slots = moved._slots
        if slots.size and not self._fly[slots].all():
            raise ValueError('release: some jobs are not in flight')
        moved.targets = np.full(moved.sources.size, -1, _I64)
        self._fly[slots] = False
        self._gone[slots] = True
        w = float(moved.complexities.sum())
        self._fly_count -= slots.size
        self._fly_work = 0.0 if self._fly_count == 0 else self._fly_work - w
        self._gone_count += slots.size
        self._gone_work += w

    def transfer(self, sources: object, targets: object, amounts: object,
                 tick: int | None = None, *, round_up: np.ndarray | None = None) -> Moved:
        """Move whole tail jobs from ``sources[k]`` to ``targets[k]``, up to ``amounts[k]``.

        ``take`` then ``deliver`` at once: every link selects from the queues as they were
        before the call, so a job moves at most once per call (and, with ``tick``, at most
        once per tick over several calls). Returns per link the work and jobs moved.
        ``round_up`` (uniforms in [0, 1), one per link) rounds each link's last job up
        stochastically, as in ``take``: unbiased in expectation.
        """
        src = self._agents(sources, 'sources')
        tgt = self._agents(targets, 'targets')
        if tgt.size != src.size:
            raise ValueError(f'transfer: {src.size} sources but {tgt.size} targets')
        if np.any(src == tgt):
            raise ValueError('transfer: a link needs source != target')
        moved = self.take(src, amounts, tick, round_up=round_up)
        self.deliver(moved, tgt)
        return moved

    # ------------------------------------------------------------------ queries

    def queued_work(self) -> np.ndarray:
        """Remaining work queued per agent (float64 (n,), a copy)."""
        return self._work.copy()

    def queued_count(self) -> np.ndarray:
        """Jobs queued per agent, the head included (int64 (n,), a copy)."""
        return self._count.copy()

    def total_queued_work(self) -> float:
        """Remaining work over all queues."""
        return float(self._work.sum())

    def total_queued_count(self) -> int:
        """Jobs over all queues."""
        return int(self._count.sum())

    def head_remaining(self) -> np.ndarray:
        """Remaining work of each agent's head job (0 for an empty queue)."""
        h = self._head
        return np.where(h >= 0, self._rem[np.maximum(h, 0)], 0.0)

    def queue(self, agent: int) -> np.ndarray:
        """Ids of agent's queued jobs, head first (walks the list: for tests and small use)."""
        out: list[int] = []
        s = int(self._head[agent])
        nxt = self._next
        while s >= 0 and len(out) <= self._size:
            out.append(s)
            s = int(nxt[s])
        return self._ids[np.asarray(out, _I64)]

    @property
    def arrived(self) -> int:
        """Jobs arrived so far."""
        return self._size

    @property
    def all_done(self) -> bool:
        """Every job that arrived is completed."""
        return int(self.completed_count.sum()) == self._size

    def makespan(self) -> int:
        """Tick of the last completion so far (-1 if none); the makespan once ``all_done``."""
        return self._last_done

    def jobs(self) -> JobTable:
        """Ids, complexities, arrival and completion ticks of every job arrived (copies)."""
        k = self._size
        return JobTable(self._ids[:k].copy(), self._cx[:k].copy(), self._arr[:k].copy(),
                        self._done[:k].copy())

    def ledger(self) -> Ledger:
        """The running totals (from incremental counters; ``check`` recomputes them)."""
        return Ledger(
            arrived_count=self._size, arrived_work=float(self.arrived_work.sum()),
            queued_count=int(self._count.sum()), queued_work=float(self._work.sum()),
            in_flight_count=self._fly_count, in_flight_work=self._fly_work,
            departed_count=self._gone_count, departed_work=self._gone_work,
            completed_count=int(self.completed_count.sum()),
            completed_work=float(self.completed_work.sum()),
            served_work=float(self.served_work.sum()),
            moved_count=int(self.sent_count.sum()), moved_work=float(self.sent_work.sum()))

    # ------------------------------------------------------------------ audit

    def check(self, rtol: float = 1e-9) -> Ledger:
        """Verify exact job conservation and the work balance; raise ``ConservationError``.

        Walks every queue from its head: each job that arrived must be in exactly one queue
        (linked consistently both ways, matching head/tail/count), in flight, departed or
        completed, never two of these; ids unique; only heads partly served; and, within
        ``rtol`` of the work arrived, queued + in flight + departed + served == arrived.
        Returns the ledger when all holds. Costs O(jobs + longest queue numpy steps).
        """
        k, n = self._size, self.n
        errors: list[str] = []
        slots, agents = self._walk_queues(errors)
        visits = np.bincount(slots, minlength=k)
        q_count = np.bincount(agents, minlength=n)
        # (np.ndarray: numpy's stub types a weighted bincount as integers; it is float64)
        q_work: np.ndarray = np.bincount(agents, weights=self._rem[slots], minlength=n)
        done = self._done[:k] >= 0
        fly = self._fly[:k]
        gone = self._gone[:k]
        self._check_places(visits, q_count, done, fly, gone, errors)
        tol = rtol * max(float(self._cx[:k].sum()), 1.0)
        self._check_work(visits > 0, q_work, done, fly, gone, tol, errors)
        ledger = self.ledger()
        if abs(ledger.work_balance) > tol:
            errors.append(f'work balance off by {ledger.work_balance!r}')
        if ledger.arrived_count != (ledger.queued_count + ledger.in_flight_count
                                    + ledger.departed_count + ledger.completed_count):
            errors.append('arrived != queued + in flight + departed + completed (counts)')
        if errors:
            raise ConservationError('; '.join(errors))
        return ledger

    def _walk_queues(self, errors: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """Walk every queue from its head: (slots, agents) of the jobs met, in walk order.

        Broken lists (a head or next pointer past the jobs arrived, a cycle, a tail that
        does not end its list, prev pointers that disagree) are noted in ``errors``.
        """
        agents = np.flatnonzero(self._head >= 0)
        if np.any((self._head < 0) != (self._tail < 0)):
            errors.append('head and tail disagree on which queues are empty')
        cur = self._head[agents]
        if np.any(cur >= self._size):
            errors.append('a head points past the jobs arrived')
            cur = np.zeros(0, _I64)
            agents = cur
        walk = _QueueWalk(self._size, self._next, self._prev, self._tail, errors)
        cur, agents, back = walk.in_step(cur, agents)
        if cur.size and not walk.broken:
            walk.one_by_one(cur, agents, back)
        if walk.heads_bad:
            errors.append('prev pointers disagree with next pointers')
        if not walk.slots:
            return np.zeros(0, _I64), np.zeros(0, _I64)
        return np.concatenate(walk.slots), np.concatenate(walk.agents)

    def _check_places(self, visits: np.ndarray, q_count: np.ndarray, done: np.ndarray,
                      fly: np.ndarray, gone: np.ndarray, errors: list[str]) -> None:
        """Each job in exactly one place; ids unique; counters and partial service sound."""
        k = self._size
        rem, cx = self._rem[:k], self._cx[:k]
        queued = visits > 0
        if np.any(visits > 1):
            errors.append(f'{int((visits > 1).sum())} jobs are queued more than once')
        places = (queued.astype(np.int8) + done + fly + gone)
        if np.any(places > 1):
            errors.append(f'{int((places > 1).sum())} jobs are in two places '
                          '(queue / in flight / departed / completed)')
        lost = places == 0
        if lost.any():
            errors.append(f'{int(lost.sum())} jobs are lost (in no queue, not in flight, '
                          'not departed, not completed)')
        if not _distinct(self._ids[:k]):
            errors.append('job ids are not unique')
        if not np.array_equal(q_count, self._count):
            errors.append('per-agent job counts disagree with the queues')
        if int(self.completed_count.sum()) != int(done.sum()):
            errors.append('completed count disagrees with the completion ticks')
        if self._fly_count != int(fly.sum()) or self._gone_count != int(gone.sum()):
            errors.append('in-flight or departed count disagrees with the jobs')
        is_head = np.zeros(k, bool)
        hs = self._head[self._head >= 0]
        is_head[hs[hs < k]] = True
        full = rem == cx
        if np.any(queued & ~is_head & ~full) or np.any((fly | gone) & ~full):
            errors.append('a job that is not in service has been partly served')
        if np.any(queued & ~((rem > 0) & (rem <= cx))):
            errors.append('a queued job has remaining work outside (0, complexity]')

    def _check_work(self, queued: np.ndarray, q_work: np.ndarray, done: np.ndarray,
                    fly: np.ndarray, gone: np.ndarray, tol: float, errors: list[str]
                    ) -> None:
        """The kept work totals (and per-agent queued work) against the jobs, within tol."""
        k = self._size
        rem, cx = self._rem[:k], self._cx[:k]
        served_true = float(cx[done].sum() + (cx - rem)[queued].sum())
        checks = (
            ('arrived work', float(self.arrived_work.sum()), float(cx.sum())),
            ('queued work', float(self._work.sum()), float(rem[queued].sum())),
            ('in-flight work', self._fly_work, float(cx[fly].sum())),
            ('departed work', self._gone_work, float(cx[gone].sum())),
            ('completed work', float(self.completed_work.sum()), float(cx[done].sum())),
            ('served work', float(self.served_work.sum()), served_true),
        )
        for name, kept, true in checks:
            if abs(kept - true) > tol:
                errors.append(f'{name}: kept {kept!r}, recomputed {true!r}')
        if np.any(np.abs(q_work - self._work) > tol):
            errors.append('per-agent queued work disagrees with the queues')
