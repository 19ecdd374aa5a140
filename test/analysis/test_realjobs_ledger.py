"""The real jobs' section of lb-analyze on synthetic bags (pure: no ROS, seconds).

Each bag is written message by message (BagWriter + the typestore) as the agents publish a
real job's life: accepted (``lb/agent_<i>/submitted``), started / requeued, moved while
waiting (JobTransfer + TransferAck), ended (JobResult on ``lb/results`` and JobsCompleted on
``lb/agent_<i>/completed``), with every agent's LoadStamped of each tick counting its waiting
jobs as the agent does (``jobs_queued``: the queue; a running job has left it). The bags of
:class:`RealBag` are scripted event by event; :func:`write_core_run` drives three agents'
cores (the action executor, one worker slot each) as the LoadAgent does, the protocol
moving waiting jobs.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from lb_consensus import analysis
from lb_consensus.analysis import report
from lb_consensus.cli.analyze import main as cli
from lb_consensus.core import realjobs
from lb_consensus.core.agent_core import AgentConfig, AgentCore, EndedJob, JobRecord
from lb_consensus.core.scenario import parse_scenario

from test_analysis import PKG, START_NS, Synth, TICK_NS, write_jobs_run

SCENARIO = """\
name: realjobs
seed: 1
ticks: 12
agents:
  productivity: [1.0, 1.0, 1.0]
  initial_queue: [0, 0, 0]
links:
  kind: list
  edges:
    - [0, 1, 1.0]
    - [1, 0, 1.0]
    - [1, 2, 1.0]
    - [2, 1, 1.0]
protocol:
  weights: paper
  step: {kind: constant, alpha: 0.2}
  mode: jobs
measurement:
  noise: none
  delay: [1.0]
"""


class RealBag:
    """A three-agent jobs-mode bag of real jobs, written tick by tick (``tick(t)`` first:
    the agents' LoadStamped of t; then the events of tick t, stamped after them)."""

    def __init__(self, path: Path, *, ticks: int = 12, running_in_queue: bool = False) -> None:
        self.b = Synth(path, SCENARIO)
        self.b.control(ticks)
        self.n = 3
        self.running_in_queue = running_in_queue  # the agent counts running jobs as queued
        self.seq = [0] * self.n
        self.batch = [0] * self.n
        self.transfer_id = [0] * self.n
        self.waiting: list[dict[int, float]] = [{} for _ in range(self.n)]
        self.running: list[dict[int, float]] = [{} for _ in range(self.n)]
        self.key: dict[int, str] = {}
        self.attempts: dict[int, int] = {}
        self.submitted_ns: dict[int, int] = {}
        self.started_ns: dict[int, int] = {}
        self.t = -1
        self.k = 0

    # -- helpers --------------------------------------------------------------------------

    def ns(self) -> int:
        """The next event's stamp in the current tick (after the tick's LoadStamped)."""
        self.k += 1
        return START_NS + self.t * TICK_NS + 1000 * self.k + 100

    def job(self, j: int, cost: float):
        return self.b.t[PKG + 'Job'](
            id=j, complexity=cost, arrival_stamp=self.b.stamp(self.submitted_ns[j]),
            arrival_tick=max(self.t, 0), key=self.key[j], attempts=self.attempts[j],
            payload=np.zeros(0, dtype=np.uint8))

    def ids(self, topic: str, agent: int, ids: list[int]) -> None:
        self.b.write(f'/lb/agent_{agent}/{topic}', 'JobsCompleted', self.ns(), agent_id=agent,
                     tick=self.t, job_ids=ids)

    # -- the agents' messages ---------------------------------------------------------------

    def tick(self, t: int) -> None:
        self.t, self.k = t, 0
        for i in range(self.n):
            w, r = self.waiting[i], self.running[i]
            queued = len(w) + (len(r) if self.running_in_queue else 0)
            self.b.load(i, t, sum(w.values()) + sum(r.values()), 1.0, jobs_queued=queued)

    def submit(self, agent: int, *keys: str, cost: float = 1.0) -> list[int]:
        """The agent accepts one job per key (one JobArrivals on its submitted topic)."""
        ns = self.ns()
        ids = []
        for key in keys:
            j = realjobs.job_id(agent, self.seq[agent])
            self.seq[agent] += 1
            self.key[j], self.attempts[j], self.submitted_ns[j] = key, 0, ns
            self.waiting[agent][j] = cost
            ids.append(j)
        self.b.write(f'/lb/agent_{agent}/submitted', 'JobArrivals', ns,
                     batch_id=self.batch[agent], tick=self.t, target_agent=agent,
                     jobs=[self.job(j, cost) for j in ids])
        self.batch[agent] += 1
        return ids

    def start(self, agent: int, *ids: int) -> None:
        for j in ids:
            self.running[agent][j] = self.waiting[agent].pop(j)
            self.attempts[j] += 1
        self.ids('started', agent, list(ids))
        for j in ids:
            self.started_ns[j] = START_NS + self.t * TICK_NS + 1000 * self.k + 100

    def requeue(self, agent: int, *ids: int) -> None:
        for j in ids:
            self.waiting[agent][j] = self.running[agent].pop(j)
        self.ids('requeued', agent, list(ids))

    def result(self, agent: int, j: int, status: int = 0, *, again: bool = False,
               finished_after_ns: int | None = None) -> None:
        """The job ends: its JobResult and its completion (``again``: a copy that ended
        before ends once more, as after a restart that ran it again)."""
        cost = self.running[agent].pop(j, 1.0) if not again else 1.0
        ns = self.ns()
        finished = ns if finished_after_ns is None else self.submitted_ns[j] + finished_after_ns
        started = self.started_ns.get(j, self.submitted_ns[j])
        self.b.write('/lb/results', 'JobResult', ns, job_id=j, key=self.key[j], agent_id=agent,
                     worker=f'sleep_worker_{agent}', status=status, attempts=self.attempts[j],
                     reason='' if status == 0 else 'exit code 1', exit_code=0 if status == 0
                     else 1, submitted=self.b.stamp(self.submitted_ns[j]),
                     started=self.b.stamp(started), finished=self.b.stamp(finished),
                     cost=cost, measured_cost=(finished - started) / TICK_NS, output_bytes=0)
        self.ids('completed', agent, [j])

    def send(self, sender: int, receiver: int, *ids: int, ack: bool = True) -> None:
        """A transfer of waiting jobs, accepted at once (``ack``) or still pending."""
        costs = {j: self.waiting[sender].pop(j) for j in ids}
        tid = self.transfer_id[sender]
        self.transfer_id[sender] += 1
        ns = self.ns()
        self.b.write(f'/lb/agent_{receiver}/transfer', 'JobTransfer', ns, transfer_id=tid,
                     sender=sender, receiver=receiver, tick=self.t, attempt=0, acked_below=0,
                     jobs=[self.job(j, c) for j, c in costs.items()])
        if ack:
            self.b.write(f'/lb/agent_{sender}/transfer_ack', 'TransferAck', self.ns(),
                         transfer_id=tid, sender=sender, receiver=receiver, tick=self.t,
                         accepted=True, job_count=len(ids), work=sum(costs.values()),
                         reason='')
            self.waiting[receiver].update(costs)

    def close(self) -> None:
        self.b.close()


def _analyse(path: Path) -> analysis.AnalysisResult:
    return analysis.analyse_run(analysis.load_run(path), sim_replicas=0)


def all_succeed(path: Path) -> RealBag:
    """Four keys on agents 0 and 1, all run and succeeded; two end in one tick on agent 0
    (two JobsCompleted of one (agent, tick), both kept)."""
    rb = RealBag(path)
    for t in range(6):
        rb.tick(t)
        if t == 0:
            a, b = rb.submit(0, 'k1', 'k2', cost=2.0)
            c, = rb.submit(1, 'k3')
            d, = rb.submit(1, 'k4')
        elif t == 1:
            rb.start(0, a, b)
            rb.start(1, c)
        elif t == 2:
            rb.result(0, a, finished_after_ns=1_000_000_000)
            rb.result(0, b, finished_after_ns=2_000_000_000)
            rb.result(1, c, finished_after_ns=3_000_000_000)
            rb.start(1, d)
        elif t == 3:
            rb.result(1, d, finished_after_ns=4_000_000_000)
    rb.close()
    return rb


def one_running(path: Path, *, running_in_queue: bool = False) -> RealBag:
    """k1 succeeded; k2 started and still running at the end; k3 waiting."""
    rb = RealBag(path, running_in_queue=running_in_queue)
    for t in range(6):
        rb.tick(t)
        if t == 0:
            a, b, c = rb.submit(2, 'k1', 'k2', 'k3')
        elif t == 1:
            rb.start(2, a)
        elif t == 2:
            rb.result(2, a)
            rb.start(2, b)
    rb.close()
    return rb


def requeued_elsewhere(path: Path) -> RealBag:
    """k1 starts on agent 0, its worker is lost (requeued), it moves to agent 1 while
    waiting and succeeds there on its second attempt; k2 is in a transfer at the end."""
    rb = RealBag(path)
    for t in range(7):
        rb.tick(t)
        if t == 0:
            a, b = rb.submit(0, 'k1', 'k2')
        elif t == 1:
            rb.start(0, a)
        elif t == 2:
            rb.requeue(0, a)
        elif t == 3:
            rb.send(0, 1, a)
        elif t == 4:
            rb.start(1, a)
        elif t == 5:
            rb.result(1, a)
        elif t == 6:
            rb.send(0, 1, b, ack=False)
    rb.close()
    return rb


def duplicate_result(path: Path) -> RealBag:
    """k1 ends twice: its agent, restarted before it committed the first end, ran it again
    (one more attempt) and ended it again; it also published that result once more (from
    its journal's outbox, restamped: the same execution). Two results, one counted."""
    rb = RealBag(path)
    for t in range(6):
        rb.tick(t)
        if t == 0:
            a, = rb.submit(1, 'k1')
        elif t == 1:
            rb.start(1, a)
        elif t == 2:
            rb.result(1, a)
        elif t == 3:  # restarted: the job runs again
            rb.attempts[a] += 1
            rb.ids('started', 1, [a])
        elif t == 4:
            rb.result(1, a, again=True)
            rb.result(1, a, again=True)  # the same execution's result published again
    rb.close()
    return rb


def accepted_twice(path: Path) -> RealBag:
    """The client retried k1 on agent 2 after a lost answer from agent 0: two copies, both
    run, both succeed; k2 fails (counted as failed, once)."""
    rb = RealBag(path)
    for t in range(5):
        rb.tick(t)
        if t == 0:
            a, c = rb.submit(0, 'k1', 'k2')
            b, = rb.submit(2, 'k1')
        elif t == 1:
            rb.start(0, a, c)
            rb.start(2, b)
        elif t == 2:
            rb.result(2, b)
            rb.result(0, a)
            rb.result(0, c, status=1)
    rb.close()
    return rb


def lost_job(path: Path) -> RealBag:
    """k2 accepted by agent 0, never run nor ended, and agent 0 does not hold it: its
    LoadStamped count it out of the queue from tick 2 (lost)."""
    rb = RealBag(path)
    for t in range(5):
        rb.tick(t)
        if t == 0:
            a, b = rb.submit(0, 'k1', 'k2')
        elif t == 1:
            rb.start(0, a)
            rb.waiting[0].pop(b)  # the agent lost it
        elif t == 2:
            rb.result(0, a)
    rb.close()
    return rb


# -- the tests --------------------------------------------------------------------------------

def test_all_succeed_balances(tmp_path):
    rb = all_succeed(tmp_path / 'bag')
    res = _analyse(tmp_path / 'bag')
    rj = res['real_jobs']
    assert rj['balanced'], rj['problems']
    assert (rj['keys'], rj['copies'], rj['results'], rj['succeeded'], rj['failed']) == \
        (4, 4, 4, 4, 0)
    assert rj['status'] == {'ended': 4, 'waiting': 0, 'running': 0, 'in_transfer': 0,
                            'lost': 0, 'accounted': 4}
    assert rj['duplicates']['results'] == 0 and rj['no_result'] == 0
    assert rj['attempts'] == {'1': 4}
    assert rj['sojourn']['count'] == 4
    assert rj['sojourn']['p50_s'] == pytest.approx(2.5) and rj['sojourn']['max_s'] == \
        pytest.approx(4.0)
    assert rj['makespan_s'] == pytest.approx(
        (rb.submitted_ns[realjobs.job_id(1, 1)] + 4e9 - rb.submitted_ns[realjobs.job_id(0, 0)])
        / 1e9)
    per = {a['agent']: a for a in rj['per_agent']}
    assert [per[i]['accepted'] for i in range(3)] == [2, 2, 0]
    assert [per[i]['jobs_run'] for i in range(3)] == [2, 2, 0]
    assert per[0]['cost'] == pytest.approx(4.0)
    assert per[1]['measured_cost'] > 0
    # the job ledger sees the real jobs end as simulated jobs do, each once
    led = res['ledger']
    assert led['kind'] == 'jobs' and led['balanced'], (led['problems'], led['listed'])
    assert led['status']['arrived'] == 4 and led['status']['completed'] == 4
    assert all(a['ok'] and a['running'] == 0 for a in led['per_agent'])


def test_real_ids_are_read_with_the_top_bit(tmp_path):
    all_succeed(tmp_path / 'bag')
    run = analysis.load_run(tmp_path / 'bag')
    assert run.real is not None
    ids = run.arrived_jobs['id']
    assert len(ids) == 4 and all(realjobs.is_real(int(j)) for j in ids)
    assert {analysis.run.job_name(j) for j in ids} == {
        str(realjobs.job_id(a, s)) for a, s in ((0, 0), (0, 1), (1, 0), (1, 1))}
    # the started ids are not completions: four completions, one per job
    assert len(run.completions['id']) == 4 and len(run.real.started['id']) == 4


@pytest.mark.parametrize('running_in_queue', [False, True])
def test_a_job_running_at_the_end_is_running_not_lost(tmp_path, running_in_queue):
    one_running(tmp_path / 'bag', running_in_queue=running_in_queue)
    res = _analyse(tmp_path / 'bag')
    rj = res['real_jobs']
    assert rj['balanced'], rj['problems']
    assert rj['status'] == {'ended': 1, 'waiting': 1, 'running': 1, 'in_transfer': 0,
                            'lost': 0, 'accounted': 3}
    assert (rj['succeeded'], rj['no_result'], rj['keys']) == (1, 2, 3)
    per = {a['agent']: a for a in rj['per_agent']}
    assert (per[2]['waiting'], per[2]['running']) == (1, 1)
    led = res['ledger']
    assert led['balanced'], (led['problems'], led['listed'])
    assert led['status']['completed'] == 1 and led['counts']['lost'] == 0
    last = led['per_agent'][2]
    assert last['running'] == 1 and last['reconstructed_queued'] == 1 and last['ok']


def test_a_requeued_job_moves_and_runs_elsewhere(tmp_path):
    requeued_elsewhere(tmp_path / 'bag')
    res = _analyse(tmp_path / 'bag')
    rj = res['real_jobs']
    assert rj['balanced'], rj['problems']
    assert rj['status'] == {'ended': 1, 'waiting': 0, 'running': 0, 'in_transfer': 1,
                            'lost': 0, 'accounted': 2}
    assert rj['succeeded'] == 1 and rj['attempts'] == {'2': 1}
    per = {a['agent']: a for a in rj['per_agent']}
    assert (per[0]['accepted'], per[0]['jobs_run']) == (2, 0)
    assert (per[1]['accepted'], per[1]['jobs_run'], per[1]['succeeded']) == (0, 1, 1)
    led = res['ledger']
    assert led['balanced'], (led['problems'], led['listed'])
    assert led['status']['in_flight'] == 1 and led['transfers']['jobs_moved'] == 1


def test_a_job_a_restarted_agent_put_back_silently_waits(tmp_path):
    # a restarted agent puts its running jobs back in its queue without a requeued record:
    # k1 (started on agent 0 before the restart) waits there, k2 moved on to agent 1
    rb = RealBag(tmp_path / 'bag')
    for t in range(6):
        rb.tick(t)
        if t == 0:
            a, b = rb.submit(0, 'k1', 'k2')
        elif t == 1:
            rb.start(0, a, b)
        elif t == 2:  # killed and restarted: both back in the queue, nothing published
            for j in (a, b):
                rb.waiting[0][j] = rb.running[0].pop(j)
        elif t == 3:
            rb.send(0, 1, b)
    rb.close()
    res = _analyse(tmp_path / 'bag')
    rj, led = res['real_jobs'], res['ledger']
    assert rj['balanced'], rj['problems']
    assert rj['status']['in_transfer'] == 0 and rj['status']['lost'] == 0
    per = {x['agent']: x for x in rj['per_agent']}
    assert (per[1]['waiting'], per[1]['running']) == (1, 0)  # k2: moved, so not running
    assert per[0]['waiting'] + per[0]['running'] == 1  # k1: its restart left no record
    assert led['balanced'], (led['problems'], led['listed'])


def test_a_second_result_of_a_key_is_counted_once_and_reported(tmp_path):
    duplicate_result(tmp_path / 'bag')
    res = _analyse(tmp_path / 'bag')
    rj = res['real_jobs']
    assert rj['balanced'], rj['problems']
    assert (rj['results'], rj['succeeded'], rj['keys'], rj['copies']) == (2, 1, 1, 1)
    dup = rj['duplicates']
    assert dup['results'] == 1 and dup['copies_run_again'] == 1
    assert any("'k1'" in line and 'further result' in line and 'attempts 2' in line
               for line in dup['listed'])
    assert rj['status']['ended'] == 1 and rj['sojourn']['count'] == 1
    assert rj['attempts'] == {'1': 1}  # the counted result: the first success
    # the job ledger: at least once execution of a real job is not a double completion
    led = res['ledger']
    assert led['balanced'] and led['counts']['double_completion'] == 0
    assert led['status']['completed'] == 1


def test_a_key_accepted_twice_succeeds_once(tmp_path):
    accepted_twice(tmp_path / 'bag')
    rj = _analyse(tmp_path / 'bag')['real_jobs']
    assert rj['balanced'], rj['problems']
    assert (rj['keys'], rj['copies'], rj['results']) == (2, 3, 3)
    assert (rj['succeeded'], rj['failed']) == (1, 1)
    assert rj['failed_by_status'] == {'failed': 1, 'timed_out': 0, 'cancelled': 0}
    dup = rj['duplicates']
    assert (dup['results'], dup['keys_accepted_twice']) == (1, 1)
    assert any("key 'k1': accepted 2 times (agents 0, 2)" in line for line in dup['listed'])
    # the counted success of k1 is the first to finish: agent 2's
    assert any('counted: succeeded on agent 2' in line for line in dup['listed'])


def test_a_job_neither_ended_nor_held_is_lost(tmp_path):
    lost_job(tmp_path / 'bag')
    res = _analyse(tmp_path / 'bag')
    rj = res['real_jobs']
    assert not rj['balanced']
    assert rj['status'] == {'ended': 1, 'waiting': 0, 'running': 0, 'in_transfer': 0,
                            'lost': 1, 'accounted': 2}
    lost = realjobs.job_id(0, 1)
    assert any(f'job {lost} ' in p and "'k2'" in p and 'lost' in p for p in rj['problems'])
    led = res['ledger']
    assert not led['balanced'] and led['counts']['lost'] == 1


def test_an_old_bag_has_no_real_jobs_section(tmp_path, capsys):
    write_jobs_run(tmp_path / 'old', ticks=12)
    run = analysis.load_run(tmp_path / 'old')
    assert run.real is None
    res = analysis.analyse_run(run, sim_replicas=0)
    assert 'real_jobs' not in res
    assert 'real_jobs' not in report.numbers(res)
    assert all('running' not in a for a in res['ledger']['per_agent'])
    assert cli([str(tmp_path / 'old'), '--out', str(tmp_path / 'out'), '--sim-replicas',
                '0']) == 0
    assert 'real jobs' not in capsys.readouterr().out
    assert f'## {report.REAL_JOBS_SECTION}\n' not in (tmp_path / 'out' / 'report.md').read_text()


def test_a_result_of_a_job_nobody_accepted_is_a_problem(tmp_path):
    rb = RealBag(tmp_path / 'bag')
    rb.tick(0)
    a, = rb.submit(0, 'k1')
    rb.tick(1)
    ghost = realjobs.job_id(1, 7)
    rb.key[ghost], rb.attempts[ghost], rb.submitted_ns[ghost] = 'ghost', 1, rb.ns()
    rb.result(1, ghost)
    rb.close()
    rj = _analyse(tmp_path / 'bag')['real_jobs']
    assert not rj['balanced']
    assert any("'ghost'" in p and 'no agent announced accepting it' in p
               for p in rj['problems'])
    assert rj['status']['waiting'] == 1


def test_lb_analyze_prints_the_real_jobs_section(tmp_path, capsys):
    accepted_twice(tmp_path / 'bag')
    out = tmp_path / 'out'
    assert cli([str(tmp_path / 'bag'), '--out', str(out), '--sim-replicas', '0']) == 0
    text = capsys.readouterr().out
    assert 'real jobs:' in text
    assert 'balanced: 2 keys, 3 copies accepted: 3 ended' in text
    assert 'keys: 1 succeeded, 1 failed' in text and 'keys accepted twice 1' in text
    assert 'measured cost' in text  # the per-agent table
    md = (out / 'report.md').read_text()
    assert f'## {report.REAL_JOBS_SECTION}\n' in md and 'keys accepted twice' in md
    data = json.loads((out / 'numbers.json').read_text())
    assert data['real_jobs']['succeeded'] == 1 and data['real_jobs']['balanced'] is True
    assert cli([str(tmp_path / 'bag'), '--out', str(out), '--sim-replicas', '0',
                '--json']) == 0
    assert json.loads(capsys.readouterr().out)['real_jobs']['duplicates']['results'] == 1


# -- three agents' cores driven as the LoadAgent drives them ----------------------------------

def _job_msg(b: Synth, j: JobRecord):
    return b.t[PKG + 'Job'](id=j.id, complexity=j.complexity, arrival_stamp=b.stamp(j.arrival_ns),
                            arrival_tick=j.arrival_tick, key=j.key, attempts=j.attempts,
                            payload=np.zeros(0, dtype=np.uint8))


class _CoreRun:
    """Three AgentCore (executor action, one job on each worker at a time; a job of cost c
    takes ceil(c) ticks) and what their nodes would publish."""

    def __init__(self, path: Path, ticks: int, lose: set[str], fail: set[str]) -> None:
        scen = parse_scenario(yaml.safe_load(SCENARIO), source=SCENARIO)
        self.b = Synth(path, SCENARIO)
        self.b.control(ticks)
        self.cores = [AgentCore(dataclasses.replace(AgentConfig.from_scenario(scen, i),
                                                    executor='action'), initial_queue=0.0)
                      for i in range(scen.n)]
        self.src, self.dst, _ = scen.links.edge_arrays(scen.n)
        self.lose, self.fail = set(lose), fail
        self.due: dict[int, tuple[int, int, int]] = {}  # job -> (agent, tick, started_ns)

    def submit(self, a: int, t: int, ns: int, keys: list[str], cost: float) -> None:
        c = self.cores[a]
        _, accepted = c.submit([(k, cost, b'') for k in keys], limits=realjobs.Limits(),
                               default_cost=1.0, tick=t, now_ns=ns)
        self.b.write(f'/lb/agent_{a}/submitted', 'JobArrivals', ns,
                     batch_id=c.counters['jobs_submitted'], tick=t, target_agent=a,
                     jobs=[_job_msg(self.b, j) for j in accepted])

    def outcomes(self, t: int, ns: int) -> None:
        for j, (a, tick, started) in list(self.due.items()):
            if tick != t:
                continue
            del self.due[j]
            key = next(r.key for r, _ in self.cores[a]._running.values() if r.id == j)
            if key in self.lose:  # the worker died mid-job: the execution is lost
                self.lose.discard(key)
                if self.cores[a].on_outcome(j, None) == 'requeued':
                    self.b.write(f'/lb/agent_{a}/requeued', 'JobsCompleted', ns, agent_id=a,
                                 tick=t, job_ids=[j])
                continue
            status = 1 if key in self.fail else 0
            self.cores[a].on_outcome(j, EndedJob(JobRecord(j, 0.0, 0, 0), status,
                                                 'exit code 1' if status else '',
                                                 f'sleep_worker_{a}', status, started, ns, 0))

    def dispatch(self, t: int, ns: int) -> None:
        for a, c in enumerate(self.cores):
            jobs = c.dispatch(1 - len(c.running_ids))
            if jobs:
                self.b.write(f'/lb/agent_{a}/started', 'JobsCompleted', ns, agent_id=a,
                             tick=t, job_ids=[j.id for j in jobs])
            for j in jobs:
                self.due[j.id] = (a, t + int(np.ceil(j.complexity)), ns)

    def loads_and_links(self, t: int, base: int) -> None:
        b = self.b
        for i, c in enumerate(self.cores):
            q = c.publish_state(t)
            cnt, w = c.counters, c.work
            b.load(i, t, q, c.p, jobs_queued=len(c.queue), jobs_arrived=cnt['jobs_arrived'],
                   jobs_completed=cnt['jobs_completed'], jobs_sent=cnt['jobs_sent'],
                   jobs_received=cnt['jobs_received'], work_completed=w['completed'],
                   transfers_pending=c.pending_count, work_pending=c.pending_work)
        links = [(int(s), int(d)) for s, d in zip(self.src, self.dst)]
        b.write('/lb/topology', 'TopologyUpdate', base - TICK_NS // 4, tick=t,
                source_agents=[s for s, _ in links], target_agents=[d for _, d in links])
        for c in self.cores:
            c.on_topology(t, [s for s, _ in links], [d for _, d in links])
            for j in c.cfg.in_links:
                o = self.cores[j]
                c.on_load(j, j, t, o._own_snapshot, o.p, base)

    def finish(self, t: int, base: int) -> None:
        b, cores = self.b, self.cores
        acts = [c.compute(t) for c in cores]
        for i, act in enumerate(acts):
            ns = base + TICK_NS // 2 + 10_000 * i
            for tr in act.transfers:
                b.write(f'/lb/agent_{tr.receiver}/transfer', 'JobTransfer', ns,
                        transfer_id=tr.transfer_id, sender=i, receiver=tr.receiver,
                        tick=tr.tick, attempt=tr.attempt, acked_below=tr.acked_below,
                        jobs=[_job_msg(b, j) for j in tr.jobs])
                ack = cores[tr.receiver].on_transfer(i, tr.receiver, tr.transfer_id,
                                                     tr.acked_below, list(tr.jobs), t)
                b.write(f'/lb/agent_{i}/transfer_ack', 'TransferAck', ns + 100,
                        transfer_id=tr.transfer_id, sender=i, receiver=tr.receiver, tick=t,
                        accepted=ack.accepted, job_count=ack.job_count, work=ack.work,
                        reason=ack.reason)
                cores[i].on_ack(tr.transfer_id, tr.receiver, ack.accepted, t)
            for giver, work in act.requests:
                cores[giver].on_request(i, t, work)
            if act.completed:
                b.write(f'/lb/agent_{i}/completed', 'JobsCompleted', ns + 200, agent_id=i,
                        tick=t, job_ids=act.completed)
            for k, e in enumerate(act.results):  # as RealJobs.publish_results
                started, finished = e.started_ns or ns, e.finished_ns or ns
                b.write('/lb/results', 'JobResult', ns + 300 + k, job_id=e.job.id,
                        key=e.job.key, agent_id=i, worker=e.worker, status=e.status,
                        attempts=e.job.attempts, reason=e.reason, exit_code=e.exit_code,
                        submitted=b.stamp(e.job.arrival_ns), started=b.stamp(started),
                        finished=b.stamp(finished), cost=e.job.complexity,
                        measured_cost=(finished - started) / TICK_NS * cores[i].p,
                        output_bytes=e.output_bytes)


def write_core_run(path: Path, *, ticks: int = 30, lose: tuple[str, ...] = ('k03',),
                   fail: tuple[str, ...] = ('k07',)) -> list[AgentCore]:
    """Twelve jobs of cost 2 submitted to agent 0 at tick 1, three to agent 2 at tick 2; the
    protocol moves waiting ones; ``lose``: the first execution of these is lost (requeued),
    ``fail``: these fail. Every tick: loads, submissions, outcomes, dispatch, the finish."""
    run = _CoreRun(path, ticks, set(lose), set(fail))
    for t in range(ticks):
        base = START_NS + t * TICK_NS
        run.loads_and_links(t, base)
        if t == 1:
            run.submit(0, t, base + 1000, [f'k{k:02d}' for k in range(12)], 2.0)
        if t == 2:
            run.submit(2, t, base + 1000, [f'k{k:02d}' for k in range(12, 15)], 2.0)
        run.outcomes(t, base + 2000)
        run.dispatch(t, base + 3000)
        run.finish(t, base)
    run.b.close()
    return run.cores


def test_agents_cores_run_real_jobs_and_every_one_is_accounted(tmp_path):
    write_core_run(tmp_path / 'bag')
    res = _analyse(tmp_path / 'bag')
    rj, led = res['real_jobs'], res['ledger']
    assert rj['balanced'], rj['problems']
    assert (rj['keys'], rj['copies'], rj['succeeded'], rj['failed']) == (15, 15, 14, 1)
    assert rj['status']['ended'] == 15 and rj['no_result'] == 0
    assert rj['attempts'] == {'1': 14, '2': 1}  # k03 ran twice (its first worker was lost)
    assert led['balanced'], (led['problems'], led['listed'])
    assert led['transfers']['jobs_moved'] > 0  # waiting real jobs moved
    per = {a['agent']: a for a in rj['per_agent']}
    assert per[1]['accepted'] == 0 and per[1]['jobs_run'] > 0  # ran jobs it received
    assert sum(a['jobs_run'] for a in rj['per_agent']) == 15
    assert all(a['ok'] for a in led['per_agent'])


def test_agents_cores_stopped_early_hold_waiting_and_running_jobs(tmp_path):
    write_core_run(tmp_path / 'bag', ticks=7)
    res = _analyse(tmp_path / 'bag')
    rj, led = res['real_jobs'], res['ledger']
    assert rj['balanced'], rj['problems']
    st = rj['status']
    assert st['waiting'] > 0 and st['running'] > 0 and st['accounted'] == 15
    assert st['ended'] + st['waiting'] + st['running'] + st['in_transfer'] == 15
    assert led['balanced'], (led['problems'], led['listed'])
    assert sum(a.get('running', 0) for a in led['per_agent']) > 0
