"""Tests of lb_consensus.core.jobs: FIFO service, whole-job transfers and exact job accounting."""

from __future__ import annotations

from dataclasses import dataclass, field

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from lb_consensus.core.jobs import ConservationError, JobQueues


def make(n: int, jobs: list[tuple[int, float]], tick: int = 0) -> JobQueues:
    """Queues of n agents holding jobs (agent, complexity), ids 0, 1, ... in that order."""
    q = JobQueues(n, capacity=4)
    if jobs:
        a, c = zip(*jobs)
        q.add(a, np.arange(len(jobs)), c, tick)
    return q


# ----------------------------------------------------------------------------- service


def test_completion_is_fifo_and_sorted_by_agent() -> None:
    q = make(2, [(0, 1.0), (1, 1.0), (0, 1.0), (0, 1.0), (1, 1.0)])
    s = q.serve([2.0, 5.0], tick=3)
    assert s.job_ids.tolist() == [0, 2, 1, 4]
    assert s.agents.tolist() == [0, 0, 1, 1]
    assert s.counts.tolist() == [2, 2]
    assert s.work.tolist() == [2.0, 2.0]       # agent 1 ran dry: 3 units lost
    s = q.serve([2.0, 5.0], tick=4)
    assert s.job_ids.tolist() == [3]
    assert q.all_done and q.makespan() == 4
    t = q.jobs()
    assert t.completion_ticks.tolist() == [3, 3, 3, 4, 3]
    assert t.sojourn_times().tolist() == [3, 3, 3, 4, 3]
    q.check()


def test_partial_service_carries_over() -> None:
    q = make(1, [(0, 2.5), (0, 1.0)])
    assert q.serve([1.0], 0).job_ids.size == 0
    assert q.head_remaining().tolist() == [1.5]
    assert q.queued_work().tolist() == [2.5]
    q.serve([1.0], 1)
    assert q.head_remaining().tolist() == [0.5]
    s = q.serve([1.0], 2)                      # 0.5 finishes job 0, 0.5 goes to job 1
    assert s.job_ids.tolist() == [0]
    assert q.head_remaining().tolist() == [0.5]
    s = q.serve([3.0], 3)
    assert s.job_ids.tolist() == [1] and s.work.tolist() == [0.5]
    led = q.check()
    assert led.served_work == 3.5 and led.completed_work == 3.5 and led.queued_count == 0


def test_several_small_jobs_in_one_tick_and_zero_productivity() -> None:
    q = make(2, [(0, 0.25)] * 5 + [(1, 1.0)])
    s = q.serve([1.1, 0.0], 0)
    assert s.job_ids.tolist() == [0, 1, 2, 3]
    assert q.queued_count().tolist() == [1, 1]
    assert q.head_remaining()[0] == pytest.approx(0.15)
    q.check()


# ----------------------------------------------------------------------------- transfer


def test_transfer_never_moves_the_head() -> None:
    q = make(2, [(0, 1.0)])
    m = q.transfer([0], [1], [100.0])
    assert m.count.tolist() == [0] and q.queued_count().tolist() == [1, 0]
    q = make(2, [(0, 1.0), (0, 1.0), (0, 1.0)])
    q.serve([0.5, 0.0], 0)                     # job 0 is in service, half done
    m = q.transfer([0], [1], [np.inf])
    assert m.count.tolist() == [2] and m.work.tolist() == [2.0]
    assert q.queue(0).tolist() == [0] and q.queue(1).tolist() == [1, 2]
    q.check()


def test_transfer_moves_whole_jobs_within_the_amount_greedily_from_the_tail() -> None:
    q = make(2, [(0, 1.0), (0, 0.4), (0, 0.3), (0, 0.5)])
    m = q.transfer([0], [1], [0.9])
    assert m.count.tolist() == [2] and m.work[0] == pytest.approx(0.8)
    assert m.job_ids.tolist() == [2, 3]        # oldest first, as they join the target
    assert q.queue(0).tolist() == [0, 1] and q.queue(1).tolist() == [2, 3]
    # the scan stops at the first job that does not fit, even if an older one would
    q = make(2, [(0, 1.0), (0, 0.1), (0, 2.0), (0, 0.5)])
    m = q.transfer([0], [1], [1.0])
    assert m.job_ids.tolist() == [3]
    # too small an amount moves nothing
    assert q.transfer([0], [1], [0.05]).count.tolist() == [0]
    q.check()


@given(st.lists(st.floats(0.01, 3.0), min_size=1, max_size=12), st.floats(0.0, 10.0))
def test_transfer_never_exceeds_the_amount(cx: list[float], amount: float) -> None:
    q = make(2, [(0, c) for c in cx])
    m = q.transfer([0], [1], [amount])
    assert m.work[0] <= amount
    moved = m.count[0]
    assert moved <= len(cx) - 1
    if moved < len(cx) - 1:                    # the next tail job would not have fitted
        assert m.work[0] + cx[len(cx) - 1 - moved] > amount


def test_round_up_takes_the_job_that_does_not_fit_when_u_is_below_r_over_c() -> None:
    jobs = [(0, 1.0), (0, 0.4), (0, 2.0), (0, 0.5)]
    # 0.5 fits; r = 0.5 is left and the next job has c = 2.0: taken iff u < 0.25
    m = make(2, jobs).transfer([0], [1], [1.0], round_up=np.array([0.2]))
    assert m.job_ids.tolist() == [2, 3] and m.work.tolist() == [2.5]
    m = make(2, jobs).transfer([0], [1], [1.0], round_up=np.array([0.25]))
    assert m.job_ids.tolist() == [3]
    # None is the old rule, u = 0 takes the next job whenever anything is left over
    assert make(2, jobs).transfer([0], [1], [1.0], round_up=None).job_ids.tolist() == [3]
    assert make(2, jobs).transfer([0], [1], [0.01], round_up=np.zeros(1)).job_ids.tolist() == [3]
    # an amount of 0 never rounds up, nor does an exact fit
    assert make(2, jobs).take([0], [0.0], round_up=np.zeros(1)).count.tolist() == [0]
    assert make(2, jobs).take([0], [0.5], round_up=np.zeros(1)).job_ids.tolist() == [3]
    # a second link from the same source goes on behind the rounded-up job
    q = make(3, jobs)
    m = q.transfer([0, 0], [1, 2], [1.0, 0.4], round_up=np.array([0.0, 0.9]))
    assert m.job_ids.tolist() == [2, 3, 1] and m.count.tolist() == [2, 1]
    assert q.queue(0).tolist() == [0] and q.queue(2).tolist() == [1]
    q.check()


def test_round_up_never_moves_the_head_nor_a_job_twice_in_a_tick() -> None:
    q = make(2, [(0, 5.0), (0, 0.2)])
    m = q.transfer([0], [1], [0.5], round_up=np.zeros(1))
    assert m.job_ids.tolist() == [1]           # the head (5.0) stays although u = 0
    assert q.queue(0).tolist() == [0]
    q = make(3, [(0, 1.0), (0, 3.0), (1, 1.0), (1, 0.1)])
    m = q.transfer([0, 1], [1, 2], [0.5, 0.5], tick=0, round_up=np.zeros(2))
    # 0 -> 1 rounds job 1 up; 1 -> 2 takes job 3, then job 2 is its head
    assert m.job_ids.tolist() == [1, 3]
    m = q.transfer([1], [2], [0.5], tick=0, round_up=np.zeros(1))
    assert m.count.tolist() == [0]             # job 1 at 1's tail moved this tick already
    assert q.transfer([1], [2], [0.5], tick=1, round_up=np.zeros(1)).job_ids.tolist() == [1]
    q.check()


@given(st.lists(st.floats(0.01, 3.0), min_size=1, max_size=12), st.floats(0.0, 10.0),
       st.floats(0.0, 1.0, exclude_max=True))
def test_round_up_exceeds_the_amount_by_less_than_one_job(cx: list[float], amount: float,
                                                           u: float) -> None:
    q = make(2, [(0, c) for c in cx])
    m = q.transfer([0], [1], [amount], round_up=np.array([u]))
    moved = int(m.count[0])
    assert moved <= len(cx) - 1
    if moved:
        assert m.work[0] - m.complexities[0] <= amount + 1e-12   # all but the oldest fit
        assert m.work[0] <= amount + m.complexities[0]   # < but for rounding
    q.check()


@pytest.mark.parametrize('ru', [[0.5, 0.5], [[0.5]], [1.0], [-0.1], [np.nan], [np.inf]])
def test_bad_round_up_is_refused(ru: list) -> None:
    q = make(2, [(0, 1.0), (0, 1.0)])
    with pytest.raises(ValueError, match='round_up'):
        q.transfer([0], [1], [1.0], round_up=np.array(ru))
    with pytest.raises(ValueError, match='round_up'):
        q.take([0], [1.0], round_up=np.array(ru))
    q.check()
    assert q.queued_count().tolist() == [2, 0]


def test_round_up_is_unbiased_for_exp_jobs_and_small_amounts() -> None:
    a, links, trials, depth = 0.3, 2000, 10, 20
    rng = np.random.default_rng(12345)
    with_ru, without = [], []
    for _ in range(trials):
        for ru in (rng.random(links), None):
            q = JobQueues(2 * links, capacity=links * depth)
            q.add(np.repeat(np.arange(links), depth), np.arange(links * depth),
                  rng.exponential(1.0, links * depth), 0)
            m = q.transfer(np.arange(links), np.arange(links, 2 * links),
                           np.full(links, a), tick=0, round_up=ru)
            (without if ru is None else with_ru).append(m.work)
            q.check()
    w = np.concatenate(with_ru)
    w0 = np.concatenate(without)
    se = w.std(ddof=1) / np.sqrt(w.size)
    se0 = w0.std(ddof=1) / np.sqrt(w0.size)
    assert abs(w.mean() - a) < 4 * se, (w.mean(), se)
    # greedy alone moves a - (1 - e^-a) ~ 0.041 on average (Poisson points of rate 1)
    assert abs(w0.mean() - (a - 1 + np.exp(-a))) < 4 * se0, (w0.mean(), se0)
    assert w0.mean() < a - 20 * se


def test_links_from_one_source_take_consecutive_blocks_in_link_order() -> None:
    q = make(3, [(0, 1.0)] * 6)
    m = q.transfer([0, 0], [1, 2], [2.0, 1.5])
    assert m.count.tolist() == [2, 1] and m.offsets.tolist() == [0, 2, 3]
    assert q.queue(1).tolist() == [4, 5] and q.queue(2).tolist() == [3]
    assert q.queue(0).tolist() == [0, 1, 2]
    q.check()


def test_received_jobs_join_in_link_order() -> None:
    q = make(3, [(0, 1.0), (0, 1.0), (1, 1.0), (1, 1.0), (2, 1.0)])
    q.transfer([1, 0], [2, 2], [1.0, 1.0])
    assert q.queue(2).tolist() == [4, 3, 1]


def test_a_job_moves_at_most_once_per_tick() -> None:
    q = make(3, [(0, 1.0), (0, 1.0), (1, 1.0), (1, 1.0)])
    m = q.transfer([0, 1], [1, 2], [5.0, 5.0], tick=0)
    # job 1 went 0 -> 1 but does not go on to 2; agent 1's own job 3 does
    assert m.job_ids.tolist() == [1, 3]
    assert q.queue(1).tolist() == [2, 1] and q.queue(2).tolist() == [3]
    # a second call in the same tick: job 1 sits at 1's tail and may not move again
    assert q.transfer([1], [2], [5.0], tick=0).count.tolist() == [0]
    assert q.transfer([1], [2], [5.0], tick=1).job_ids.tolist() == [1]
    q.check()


def test_take_and_deliver_keep_jobs_in_flight() -> None:
    q = make(2, [(0, 1.0), (0, 2.0), (0, 3.0)])
    m = q.take([0], [10.0], tick=0)
    led = q.check()
    assert (led.in_flight_count, led.in_flight_work) == (2, 5.0)
    assert q.queued_work().tolist() == [1.0, 0.0]
    assert m.complexities.tolist() == [2.0, 3.0] and m.arrival_ticks.tolist() == [0, 0]
    q.serve([1.0, 1.0], 0)
    q.deliver(m, [1])
    assert q.queue(1).tolist() == [1, 2]
    with pytest.raises(ValueError, match='already delivered'):
        q.deliver(m, [1])
    led = q.check()
    assert led.in_flight_count == 0 and led.moved_count == 2
    assert q.sent_count.tolist() == [2, 0] and q.received_work.tolist() == [0.0, 5.0]


def test_release_lets_jobs_depart() -> None:
    q = make(1, [(0, 1.0), (0, 2.0), (0, 0.5)])
    m = q.take([0], [3.0])
    assert m.job_ids.tolist() == [1, 2]
    q.release(m)
    led = q.check()
    assert (led.departed_count, led.departed_work, led.queued_count) == (2, 2.5, 1)
    with pytest.raises(ValueError, match='released'):
        q.deliver(m, [0])
    q._gone[1] = False                         # forget that job 1 departed
    with pytest.raises(ConservationError, match='lost'):
        q.check()


@pytest.mark.parametrize('call, match', [
    (lambda q: q.transfer([0], [1], [-1.0]), 'amounts'),
    (lambda q: q.transfer([0], [1], [np.nan]), 'amounts'),
    (lambda q: q.transfer([0], [0], [1.0]), 'source != target'),
    (lambda q: q.transfer([0], [5], [1.0]), 'targets'),
    (lambda q: q.add([0, 1], [7, 7], [1.0, 1.0], 0), 'duplicate'),
    (lambda q: q.add([0], [1], [1.0], 0), 'already arrived'),
    (lambda q: q.add([0], [9], [0.0], 0), 'complexities'),
    (lambda q: q.serve([1.0, -1.0], 0), 'productivities'),
    (lambda q: q.serve([1.0], 0), 'expected 2'),
])
def test_bad_input_is_refused(call, match: str) -> None:
    q = make(2, [(0, 1.0), (0, 1.0)])
    with pytest.raises(ValueError, match=match):
        call(q)
    q.check()


def test_same_inputs_give_same_outputs() -> None:
    def run() -> tuple:
        rng = np.random.default_rng(5)
        q = JobQueues(8)
        q.add(rng.integers(0, 8, 500), np.arange(500), rng.exponential(1.0, 500), 0)
        out = []
        for t in range(50):
            out.append(q.serve(rng.uniform(0.5, 1.5, 8), t).job_ids)
            s = rng.integers(0, 8, 20)
            out.append(q.transfer(s, (s + rng.integers(1, 8, 20)) % 8,
                                  rng.uniform(0, 2, 20), tick=t).job_ids)
        return out, [q.queue(i).tolist() for i in range(8)], q.jobs().completion_ticks

    a, b = run(), run()
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0]))
    assert a[1] == b[1] and np.array_equal(a[2], b[2])


# ----------------------------------------------------------------------------- check() fails


def corrupt_cases() -> dict:
    def drop(q: JobQueues) -> None:            # unlink job 1 from agent 0's queue 0, 1, 2
        q._next[0] = 2
        q._prev[2] = 0

    def drop_tail(q: JobQueues) -> None:       # forget agent 1's only job
        q._head[1] = q._tail[1] = -1

    def duplicate(q: JobQueues) -> None:       # agent 1's queue runs on into agent 0's
        q._next[3] = 1

    def duplicate_id(q: JobQueues) -> None:
        q._ids[2] = 0

    def completed_and_queued(q: JobQueues) -> None:
        q._done[2] = 0

    def work_lost(q: JobQueues) -> None:
        q._rem[0] -= 0.25

    def count_off(q: JobQueues) -> None:
        q._count[0] += 1

    return {'drop': (drop, 'lost'), 'drop_tail': (drop_tail, 'lost'),
            'duplicate': (duplicate, 'more than once'), 'duplicate_id': (duplicate_id, 'ids'),
            'completed_and_queued': (completed_and_queued, 'two places'),
            'work_lost': (work_lost, 'work'), 'count_off': (count_off, 'counts')}


@pytest.mark.parametrize('name', sorted(corrupt_cases()))
def test_check_fails_on_a_lost_or_duplicated_job(name: str) -> None:
    q = make(2, [(0, 1.0), (0, 1.0), (0, 1.0), (1, 1.0)])
    q.check()
    corrupt, match = corrupt_cases()[name]
    corrupt(q)
    with pytest.raises(ConservationError, match=match):
        q.check()


def test_check_finds_a_cycle() -> None:
    q = make(1, [(0, 1.0)] * 3)
    q._next[2] = 0
    with pytest.raises(ConservationError, match='cycle|tail'):
        q.check()


def test_check_on_long_queues_uses_both_walks() -> None:
    q = make(8, [(i % 8, 1.0) for i in range(200)] + [(0, 1.0)] * 300)
    q.check()
    q._next[int(q._prev[q._tail[0]])] = -1     # cut the long queue's last job off
    with pytest.raises(ConservationError, match='lost'):
        q.check()


# ----------------------------------------------------------------------------- property


@dataclass
class Ref:
    """A plain-Python model of the same rules: lists of [id, complexity, remaining, moved]."""

    n: int
    queues: list = field(default_factory=list)
    flights: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.queues = [[] for _ in range(self.n)]

    def add(self, agents, ids, cx) -> None:
        for a, i, c in zip(agents, ids, cx):
            self.queues[a].append([i, c, c, None])

    def serve(self, p) -> list[int]:
        done = []
        for a, cap in enumerate(p):
            qa = self.queues[a]
            while qa and cap > 0:
                if qa[0][2] <= cap:
                    cap -= qa[0][2]
                    done.append(qa.pop(0)[0])
                else:
                    qa[0][2] -= cap
                    cap = 0.0
        return done

    def take(self, src, amt, tick, ru=None) -> list[list]:
        left = [len(qa) for qa in self.queues]     # selections use the queues before the call
        blocks = []
        for k, (s, b) in enumerate(zip(src, amt)):
            block = []
            qa = self.queues[s]
            while left[s] > 1 and qa[left[s] - 1][3] != tick and qa[left[s] - 1][1] <= b:
                b -= qa[left[s] - 1][1]
                left[s] -= 1
                block.insert(0, qa[left[s]])
            if (ru is not None and left[s] > 1 and qa[left[s] - 1][3] != tick
                    and ru[k] < b / qa[left[s] - 1][1]):
                left[s] -= 1
                block.insert(0, qa[left[s]])
            blocks.append(block)
        for s, qa in enumerate(self.queues):
            del qa[left[s]:]
        for block in blocks:
            for job in block:
                job[3] = tick
        return blocks

    def deliver(self, blocks, tgt) -> None:
        for t, block in zip(tgt, blocks):
            self.queues[t].extend(block)


amounts = st.one_of(st.sampled_from([0.0, 0.25, 0.5, 1.0, 2.0]), st.floats(0.0, 4.0))
complexity = st.one_of(st.sampled_from([0.25, 0.5, 1.0, 1.5]), st.floats(0.01, 3.0))


@st.composite
def scenarios(draw) -> tuple[int, list]:
    n = draw(st.integers(1, 5))
    agent = st.integers(0, n - 1)
    uniform = st.one_of(st.sampled_from([0.0, 0.5]), st.floats(0.0, 1.0, exclude_max=True))
    link = st.tuples(agent, agent, amounts, uniform).filter(lambda x: x[0] != x[1])
    links = st.tuples(st.lists(link, max_size=8) if n > 1 else st.just([]), st.booleans())
    op = st.one_of(
        st.tuples(st.just('add'), st.lists(st.tuples(agent, complexity), max_size=10)),
        st.tuples(st.just('serve'), st.lists(st.floats(0.0, 3.0), min_size=n, max_size=n)),
        st.tuples(st.just('transfer'), links),
        st.tuples(st.just('take'), links),
        st.tuples(st.just('deliver'), st.lists(agent, min_size=8, max_size=8)),
        st.tuples(st.just('release'), st.none()),
    )
    return n, draw(st.lists(op, max_size=40))


@settings(max_examples=300, deadline=None)
@given(scenarios())
def test_random_operations_conserve_jobs_and_match_a_reference(scenario) -> None:
    n, ops = scenario
    q = JobQueues(n, capacity=2)
    ref = Ref(n)
    pending: list = []
    next_id = 0
    tick = 0
    departed = 0
    moved_at: dict[int, int] = {}              # job id -> tick of its last move
    for kind, arg in ops:
        if kind == 'add':
            ids = list(range(next_id, next_id + len(arg)))[::-1]   # ids need not increase
            next_id += len(arg)
            ag = [a for a, _ in arg]
            cx = [c for _, c in arg]
            q.add(ag, ids, cx, tick)
            ref.add(ag, ids, cx)
        elif kind == 'serve':
            assert q.serve(arg, tick).job_ids.tolist() == ref.serve(arg)
            tick += 1
        elif kind in ('transfer', 'take'):
            lk, use_ru = arg
            src = [s for s, _, _, _ in lk]
            tgt = [t for _, t, _, _ in lk]
            amt = [a for _, _, a, _ in lk]
            ru = np.array([u for _, _, _, u in lk], float) if use_ru else None
            heads = [q.queue(a)[:1].tolist() for a in range(n)]
            blocks = ref.take(src, amt, tick, ru)
            if kind == 'transfer':
                m = q.transfer(src, tgt, amt, tick=tick, round_up=ru)
                ref.deliver(blocks, tgt)
            else:
                m = q.take(src, amt, tick=tick, round_up=ru)
                pending.append((m, blocks))
            assert m.count.tolist() == [len(b) for b in blocks]
            assert m.job_ids.tolist() == [job[0] for b in blocks for job in b]
            for a in range(n):                     # a queue's head never moves
                if heads[a]:
                    assert q.queue(a)[:1].tolist() == heads[a]
            for i in m.job_ids.tolist():
                assert moved_at.get(i) != tick     # at most once per tick
                moved_at[i] = tick
            a_ = np.asarray(amt, float)
            if ru is None:
                assert np.all(m.work <= a_)
            else:                                  # at most one job beyond the amount
                for k in range(len(lk)):
                    c = m.complexities[m.offsets[k]:m.offsets[k + 1]]
                    if c.size:
                        assert c[1:].sum() <= a_[k] + 1e-9 and c.sum() < a_[k] + c[0] + 1e-9
        elif kind == 'release' and pending:
            m, blocks = pending.pop(0)
            q.release(m)
            departed += sum(len(b) for b in blocks)
        elif kind == 'deliver' and pending:
            m, blocks = pending.pop(0)
            tgt = arg[:m.sources.size]
            q.deliver(m, tgt)
            ref.deliver(blocks, tgt)
        led = q.check()
        for a in range(n):
            assert q.queue(a).tolist() == [job[0] for job in ref.queues[a]]
            assert q.queued_work()[a] == pytest.approx(sum(j[2] for j in ref.queues[a]),
                                                       abs=1e-9)
        assert led.arrived_count == next_id
        assert led.in_flight_count == sum(len(b) for _, bl in pending for b in bl)
        assert led.departed_count == departed
