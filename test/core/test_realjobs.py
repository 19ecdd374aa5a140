"""Real jobs in the agent's core (no ROS): submission checks, dispatch to a worker, outcomes,
lost executions, the journal, and every accepted job in exactly one place."""

from __future__ import annotations

import dataclasses
import json

import pytest

from conftest import REPO
from lb_consensus.core.agent_core import AgentConfig, AgentCore, EndedJob, TickActions
from lb_consensus.core.realjobs import agent_of, is_real, job_id, Limits
from lb_consensus.core.scenario import load_scenario

SIX = load_scenario(REPO / 'config' / 'six_node.yaml')


def core(executor: str = 'action', agent: int = 1, **kw) -> AgentCore:
    cfg = AgentConfig.from_scenario(SIX, agent, mode='jobs')
    cfg = dataclasses.replace(cfg, executor=executor, **kw)
    return AgentCore(cfg, initial_jobs=[], initial_queue=0.0)


def submit(c: AgentCore, jobs, limits: Limits = Limits(), tick: int = 0):
    return c.submit(jobs, limits=limits, default_cost=1.5, tick=tick, now_ns=10**9)


def places(c: AgentCore) -> list[int]:
    """Every job id the agent holds: queued, running, ended but not yet reported."""
    return c.queued_ids() + c.running_ids + [e.job.id for e in c._ended]


def test_ids_name_the_accepting_agent_and_never_collide_with_simulated_ones():
    ids = {job_id(a, s) for a in (0, 1, 1023) for s in (0, 1, 2**40 - 1)}
    assert len(ids) == 9 and all(is_real(i) for i in ids)
    assert {agent_of(i) for i in ids} == {0, 1, 1023}
    assert not is_real(10**6)
    with pytest.raises(ValueError):
        job_id(0, 2**40)


@pytest.mark.parametrize('job, reason', [
    (('', 1.0, b''), 'bad key'),
    (('k' * 257, 1.0, b''), 'bad key'),
    (('a', float('nan'), b''), 'bad cost'),
    (('a', -1.0, b''), 'bad cost'),
    (('a', 0.0, b''), 'bad cost'),
    (('a', 1.0, b'x' * 65537), 'payload too large'),
])
def test_a_malformed_job_is_refused_with_its_reason(job, reason):
    c = core()
    answers, accepted = submit(c, [job])
    assert answers[0][0] is False and answers[0][2].startswith(reason), answers
    assert accepted == [] and places(c) == [] and c.counters['submissions_refused'] == 1


def test_bounds_duplicates_and_stopping_refuse_and_accept_the_rest():
    c = core()
    answers, accepted = submit(c, [('a', 2.0, b'p'), ('b', None, b''), ('a', 1.0, b''),
                                   ('c', 1.0, b'')], Limits(max_jobs=2))
    assert [a[0] for a in answers] == [True, True, False, False]
    assert answers[2][2].startswith('duplicate key') and answers[3][2].startswith(
        'queue full (jobs)')
    assert [j.key for j in accepted] == ['a', 'b'] and accepted[1].complexity == 1.5
    assert accepted[0].payload == b'p' and accepted[0].arrival_ns == 10**9
    answers, _ = submit(c, [('d', 10.0, b'')], Limits(max_work=5.0))
    assert answers[0][2].startswith('queue full (work)')
    c.stopping = True
    assert submit(c, [('e', 1.0, b'')])[0][0][2] == 'agent stopping'
    assert sorted(places(c)) == sorted(j.id for j in accepted)


def test_dispatch_is_fifo_and_outcomes_end_jobs_once():
    c = core()
    _, jobs = submit(c, [(f'k{i}', 1.0, b'') for i in range(4)])
    first = c.dispatch(2)
    assert [j.key for j in first] == ['k0', 'k1'] and all(j.attempts == 1 for j in first)
    assert c.running_ids == [j.id for j in first] and len(c.queue) == 2
    assert c.on_outcome(first[0].id, EndedJob(first[0], 0, worker='w', exit_code=0)) == 'ended'
    assert c.on_outcome(first[0].id, EndedJob(first[0], 0)) == 'unknown'  # a second result
    out = c.finish(0, TickActions(step_size=0.1))
    assert out.completed == [first[0].id] and out.results[0].worker == 'w'
    assert sorted(places(c)) == sorted(j.id for j in jobs[1:])


def test_a_lost_execution_requeues_then_fails_after_max_attempts():
    c = core(max_attempts=2)
    _, (job, other) = submit(c, [('bad', 1.0, b''), ('good', 1.0, b'')])
    run = c.dispatch(1)[0]
    assert c.on_outcome(run.id, None) == 'requeued'
    # the lost job waits behind the other one: it does not block the queue
    assert [j.key for j in c.dispatch(2)] == ['good', 'bad']
    assert c.on_outcome(job.id, None) == 'ended'
    out = c.finish(0, TickActions(step_size=0.1))
    failed = [e for e in out.results if e.job.key == 'bad'][0]
    assert failed.status == 1 and 'worker lost 2 times' in failed.reason
    assert failed.job.attempts == 2 and c.counters['jobs_requeued'] == 1
    assert c.running_ids == [other.id]


def test_the_journal_keeps_keys_and_puts_running_jobs_back():
    c = core()
    _, jobs = submit(c, [('a', 1.0, b'\x00\xff'), ('b', 1.0, b'')])
    running = c.dispatch(1)[0]
    snap = json.loads(json.dumps(c.snapshot()))  # what the journal stores
    again = core()
    again.restore(snap)
    assert sorted(again.queued_ids()) == sorted(j.id for j in jobs) and not again.running_ids
    back = [j for j in again.queue.records() if j.id == running.id][0]
    assert back.attempts == 1 and back.payload == b'\x00\xff' and back.key == 'a'
    assert submit(again, [('a', 1.0, b'')])[0][0][2].startswith('duplicate key')
    new = submit(again, [('z', 1.0, b'')])[1][0]
    assert new.id not in {j.id for j in jobs}  # the sequence goes on


def test_running_work_counts_in_the_load_until_the_result():
    c = core()
    submit(c, [('a', 3.0, b''), ('b', 2.0, b'')])
    c.dispatch(1)
    assert c.publish_state(0) == pytest.approx(5.0)
    p = c.p
    assert c.publish_state(1) == pytest.approx(2.0 + max(3.0 - p, 0.0))


def test_the_simulated_executor_reports_results_of_real_jobs():
    c = core(executor='simulated')
    _, (job,) = submit(c, [('a', 0.5, b'')])
    out = c.finish(0, TickActions(step_size=0.1))
    assert out.completed == [job.id] and [e.job.key for e in out.results] == ['a']
    assert out.results[0].status == 0 and out.results[0].worker == 'simulated'


def test_a_planned_shutdown_hands_every_waiting_job_to_the_neighbours():
    c = core(executor='simulated', agent=3)
    _, jobs = submit(c, [(f'k{i}', 1.0 + i % 3, b'') for i in range(12)])
    c.stopping = True
    out = TickActions(step_size=0.1)
    targets = [1, 4]
    assert c.handoff(0, targets, out) == 12
    assert {t.receiver for t in out.transfers} == set(targets) and len(c.queue) == 0
    sent = sorted(j.id for t in out.transfers for j in t.jobs)
    assert sent == sorted(j.id for j in jobs)  # each once
    shares = {t.receiver: sum(j.complexity for j in t.jobs) for t in out.transfers}
    p = SIX.agents.productivity
    assert shares[4] / sum(shares.values()) == pytest.approx(p[4] / (p[1] + p[4]), abs=0.2)
    assert not c.drained  # until the receivers acknowledge
    refused = out.transfers[0]
    c.on_ack(refused.transfer_id, refused.receiver, False, 0)  # refused: back in the queue
    c.on_ack(out.transfers[1].transfer_id, out.transfers[1].receiver, True, 0)
    assert sorted(c.queued_ids()) == sorted(j.id for j in refused.jobs)
    again = TickActions(step_size=0.1)
    c.handoff(1, targets, again)
    for tr in again.transfers:
        c.on_ack(tr.transfer_id, tr.receiver, True, 1)
    assert c.drained and c.counters['jobs_sent'] == 12


def test_a_stopping_agent_refuses_new_transfers_and_pulls_nothing():
    c = core(executor='simulated', agent=3)
    c.stopping = True
    job = submit(core(agent=1), [('x', 1.0, b'')])[1][0]
    ack = c.on_transfer(4, 3, 0, 0, [job], 0)
    assert not ack.accepted and ack.reason == 'agent stopping' and c.queued_ids() == []


def test_an_idle_worker_takes_jobs_received_before_the_finish_and_each_runs_once():
    c = core(agent=3)  # agent 3 hears 4 in six_node
    jobs = submit(core(agent=4), [(f't{i}', 1.0, b'') for i in range(3)])[1]
    assert c.on_transfer(4, 3, 0, 0, jobs, 0).accepted  # tick 0, before 3's finish
    assert len(c.queue) == 0 and len(c._inbox) == 3  # not in the queue before the finish
    run = c.dispatch(2)
    assert [j.key for j in run] == ['t0', 't1'] and c.running_ids == [j.id for j in run]
    c.finish(0, TickActions(step_size=0.1))  # the rest joins the queue, once
    assert c.queued_ids() == [jobs[2].id] and c.dispatch(5)[0].key == 't2'
    assert sorted(places(c)) == sorted(j.id for j in jobs)
    assert c.on_transfer(4, 3, 0, 0, jobs, 0).duplicate  # a resend: nothing twice
    assert sorted(places(c)) == sorted(j.id for j in jobs)
