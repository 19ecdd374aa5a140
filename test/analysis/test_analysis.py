"""lb_consensus.analysis / lb-analyze on synthetic bags (pure: no ROS, a few seconds)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lb_consensus import analysis, bags
from lb_consensus.core import workload
from lb_consensus.core.agent_core import AgentConfig, AgentCore, JobRecord
from lb_consensus.analysis import AnalysisError
from lb_consensus.cli.analyze import main as cli
from lb_consensus.core.scenario import parse_scenario

import yaml

PKG = 'lb_consensus_msgs/msg/'
TICK_NS = 100_000_000
START_NS = 1_700_000_000 * 1_000_000_000

SCENARIO = """\
name: tiny
seed: 3
ticks: 40
agents:
  productivity: [2.0, 1.0, 1.5]
  initial_queue: [40, 5, 10]
links:
  kind: list
  edges:
    - [1, 0, 0.5]
    - [0, 1, 1.0]
    - [2, 1, 1.0]
    - [1, 2, 1.0]
protocol:
  weights: paper
  step: {kind: constant, alpha: 0.2}
  mode: jobs
measurement:
  noise: none
  delay: [1.0]
arrivals:
  kind: stream
  count: 6
  window: [3, 12]
  mean_interarrival: 1.0
  complexity: {kind: fixed, value: 2.0}
"""


ARRAY_FIELDS = {'source_agents': np.uint32, 'target_agents': np.uint32, 'neighbors': np.uint32,
                'delay_ticks': np.int32, 'job_ids': np.uint64}


class Synth:
    """A bag written message by message from the typestore's classes."""

    def __init__(self, path: Path, text: str = SCENARIO, mode: str = 'jobs') -> None:
        self.store = bags.typestore()
        self.w = bags.BagWriter(path, store=self.store).open()
        self.text = text
        self.mode = mode
        self.t = self.store.types

    def stamp(self, ns: int):
        return self.t['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9)

    def header(self, ns: int):
        return self.t['std_msgs/msg/Header'](stamp=self.stamp(ns), frame_id='')

    def write(self, topic: str, kind: str, ns: int, **fields) -> None:
        if not self.w.has_topic(topic):
            self.w.add_topic(topic, PKG + kind)
        for key, dt in ARRAY_FIELDS.items():
            if key in fields:
                fields[key] = np.asarray(fields[key], dtype=dt)
        msg = self.t[PKG + kind](header=self.header(ns), **fields)
        self.w.write(topic, self.store.serialize_cdr(msg, PKG + kind), ns + 500_000)

    def control(self, ticks: int) -> None:
        self.write('/lb/control', 'RunControl', START_NS - TICK_NS,
                   start_time=self.stamp(START_NS), tick_period=0.1, ticks=ticks,
                   scenario_name='tiny', scenario_yaml=self.text, mode=self.mode)

    def job(self, j: JobRecord):
        return self.t[PKG + 'Job'](id=j.id, complexity=j.complexity,
                                   arrival_stamp=self.stamp(START_NS), arrival_tick=j.arrival_tick,
                                   key='', attempts=0, payload=np.zeros(0, dtype=np.uint8))

    def load(self, i: int, t: int, q: float, p: float, **extra) -> None:
        fields = dict(agent_id=i, tick=t, queue_length=q, productivity=p, load=q / p,
                      jobs_queued=0, jobs_arrived=0, jobs_completed=0, jobs_sent=0,
                      jobs_received=0, work_completed=0.0, work_sent=0.0, work_received=0.0,
                      transfers_pending=0, work_pending=0.0, step_size=0.0, control=0.0)
        fields.update(extra)
        self.write(f'/lb/agent_{i}/load', 'LoadStamped', START_NS + t * TICK_NS + i, **fields)

    def close(self) -> None:
        self.w.close()


def write_jobs_run(path: Path, *, ticks: int = 40, drop_completion: int | None = None,
                   double_completion: int | None = None, ack_lag: int = 0,
                   drop_arrival_ack: int | None = None) -> dict:
    """A consistent jobs-mode run: three AgentCore driven in process, everything recorded.

    ``drop_completion``: leave that job's completion out of the bag (a lost job);
    ``double_completion``: report that job's completion a second time, by another agent;
    ``ack_lag``: receivers' acknowledgements carry a tick that lags by this much (a late
    receiver's clock); ``drop_arrival_ack``: leave that batch's ArrivalAck out (the
    recorder missed it).
    """
    scen = parse_scenario(yaml.safe_load(SCENARIO), source=SCENARIO)
    b = Synth(path)
    b.control(ticks)
    init = workload.initial_jobs(scen)
    new = workload.generate_jobs(scen)
    cores = []
    for i in range(scen.n):
        recs = [JobRecord(int(k), float(init.complexities[k]), 0, 0)
                for k in np.nonzero(init.agents == i)[0]]
        cores.append(AgentCore(AgentConfig.from_scenario(scen, i), initial_jobs=recs))
    src, dst, _ = scen.links.edge_arrays(scen.n)
    rng = np.random.default_rng(0)
    last_ctrl = [(0.0, 0.0)] * scen.n
    batch = 0
    completed_ids: list[tuple[int, int, int]] = []
    for t in range(ticks):
        base = START_NS + t * TICK_NS
        # arrivals of tick t (one batch per job), applied and acknowledged
        for k in np.nonzero(new.ticks == t)[0]:
            a = int(new.agents[k])
            job = JobRecord(init.count + int(k), float(new.complexities[k]), base, t)
            b.write(f'/lb/agent_{a}/arrivals', 'JobArrivals', base, batch_id=batch, tick=t,
                    target_agent=a, jobs=[b.job(job)])
            cores[a].on_arrivals(batch, [job])
            if batch != drop_arrival_ack:
                b.write('/lb/arrival_ack', 'ArrivalAck', base + 1000, batch_id=batch,
                        agent_id=a, tick=t, job_count=1)
            batch += 1
        for i, c in enumerate(cores):
            q = c.publish_state(t)
            cnt, w = c.counters, c.work
            b.load(i, t, q, c.p, jobs_queued=len(c.queue), jobs_arrived=cnt['jobs_arrived'],
                   jobs_completed=cnt['jobs_completed'], jobs_sent=cnt['jobs_sent'],
                   jobs_received=cnt['jobs_received'], work_completed=w['completed'],
                   work_sent=w['sent'], work_received=w['received'],
                   transfers_pending=c.pending_count, work_pending=c.pending_work,
                   step_size=last_ctrl[i][0], control=last_ctrl[i][1])
        open_ = [(int(s), int(d)) for s, d in zip(src, dst)
                 if (s, d) != (1, 0) or rng.random() < 0.5]
        b.write('/lb/topology', 'TopologyUpdate', base - TICK_NS // 4, tick=t,
                source_agents=[s for s, _ in open_], target_agents=[d for _, d in open_])
        for c in cores:
            c.on_topology(t, [s for s, _ in open_], [d for _, d in open_])
            for j in c.cfg.in_links:
                o = cores[j]
                o_q = o._own_snapshot
                c.on_load(j, j, t, o_q, o.p, base)
        acts = []
        for i, c in enumerate(cores):
            act = c.compute(t)
            acts.append(act)
            last_ctrl[i] = (act.step_size, act.control)
        for i, act in enumerate(acts):
            ns = base + TICK_NS // 2 + 10 * i
            for tr in act.transfers:
                b.write(f'/lb/agent_{tr.receiver}/transfer', 'JobTransfer', ns,
                        transfer_id=tr.transfer_id, sender=i, receiver=tr.receiver, tick=tr.tick,
                        attempt=tr.attempt, acked_below=tr.acked_below,
                        jobs=[b.job(j) for j in tr.jobs])
                ack = cores[tr.receiver].on_transfer(i, tr.receiver, tr.transfer_id,
                                                     tr.acked_below, list(tr.jobs), t)
                b.write(f'/lb/agent_{i}/transfer_ack', 'TransferAck', ns + 100,
                        transfer_id=tr.transfer_id, sender=i, receiver=tr.receiver,
                        tick=max(t - ack_lag, 0),
                        accepted=ack.accepted, job_count=ack.job_count, work=ack.work,
                        reason=ack.reason)
                cores[i].on_ack(tr.transfer_id, tr.receiver, ack.accepted, t)
            for giver, work in act.requests:
                cores[giver].on_request(i, t, work)
            ids = [j for j in act.completed if j != drop_completion]
            if ids:
                b.write(f'/lb/agent_{i}/completed', 'JobsCompleted', ns + 200, agent_id=i,
                        tick=t, job_ids=ids)
                completed_ids += [(j, i, t) for j in ids]
            if act.delays:
                b.write(f'/lb/agent_{i}/delay', 'LinkDelay', ns + 300, agent_id=i, tick=t,
                        neighbors=list(act.delays), delay_ticks=list(act.delays.values()))
    if double_completion is not None:
        j, i, t = next(x for x in completed_ids if x[0] == double_completion)
        other = (i + 1) % scen.n
        b.write(f'/lb/agent_{other}/completed', 'JobsCompleted',
                START_NS + (ticks - 1) * TICK_NS + TICK_NS // 2, agent_id=other,
                tick=ticks - 1, job_ids=[j])
    b.close()
    return {'cores': cores, 'completed': completed_ids, 'initial': init.count,
            'new': new.count}


@pytest.fixture(scope='module')
def jobs_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('a') / 'jobs'
    info = write_jobs_run(path)
    return path, info


def test_a_consistent_jobs_run_balances(jobs_bag):
    path, info = jobs_bag
    run = analysis.load_run(path)
    assert run.mode == 'jobs' and run.n == 3 and run.ticks == 40
    assert run.missing_ticks == 0 and not run.warnings
    led = analysis.ledger(run)
    assert led['balanced'], led['problems'] + [x for v in led['listed'].values() for x in v]
    s = led['status']
    assert s['arrived'] == info['initial'] + info['new']
    assert s['completed'] == len(info['completed'])
    assert s['accounted'] == s['arrived']
    assert all(a['ok'] for a in led['per_agent'])
    assert led['transfers']['sent'] > 0  # the run did move jobs
    met = analysis.metrics(run)
    so = met['sojourn']
    assert so['completed'] == len(info['completed'])


def test_a_late_receivers_ticks_do_not_unbalance_the_ledger(tmp_path):
    # acks stamped a tick before the transfer was sent: the ledger must order each
    # acceptance after its send (and before the receiver sends the job on)
    info = write_jobs_run(tmp_path / 'late', ack_lag=1)
    led = analysis.ledger(analysis.load_run(tmp_path / 'late'))
    assert led['transfers']['sent'] > 0
    assert led['balanced'], led['problems'] + [x for v in led['listed'].values() for x in v]
    assert led['status']['completed'] == len(info['completed'])


def test_a_missed_arrival_ack_is_inferred_from_what_happened_to_its_jobs(tmp_path, jobs_bag):
    _, info = jobs_bag
    # the first new job to be completed: its batch's ack is left out of the bag
    first_new = min(j for j, _, _ in info['completed'] if j >= info['initial'])
    batch = first_new - info['initial']  # one batch per job, in order
    write_jobs_run(tmp_path / 'b', drop_arrival_ack=batch)
    led = analysis.ledger(analysis.load_run(tmp_path / 'b'))
    assert led['arrival_acks_inferred'] == 1 and not led['bag_complete']
    assert led['balanced'], led['problems'] + [x for v in led['listed'].values() for x in v]
    assert led['status']['arrived'] == info['initial'] + info['new']


def test_lost_job_is_reported_by_id(tmp_path, jobs_bag):
    _, info = jobs_bag
    victim = info['completed'][0][0]
    write_jobs_run(tmp_path / 'b', drop_completion=victim)
    led = analysis.ledger(analysis.load_run(tmp_path / 'b'))
    assert not led['balanced']
    assert led['counts']['lost'] == 1
    assert led['listed']['lost'][0].startswith(f'job {victim}:')


def test_double_completion_is_reported_by_id(tmp_path, jobs_bag):
    _, info = jobs_bag
    victim = info['completed'][-1][0]
    write_jobs_run(tmp_path / 'b', double_completion=victim)
    led = analysis.ledger(analysis.load_run(tmp_path / 'b'))
    assert not led['balanced']
    assert led['counts']['double_completion'] == 1
    assert led['listed']['double_completion'][0].startswith(f'job {victim}:')


FLUID = SCENARIO.split('arrivals:')[0].replace('mode: jobs', 'mode: paper') \
    + 'arrivals: {kind: none}\n'


def test_metrics_of_known_loads(tmp_path):
    b = Synth(tmp_path / 'f', FLUID, mode='paper')
    b.control(3)
    p = [2.0, 1.0, 1.5]
    qs = [[40.0, 5.0, 10.0], [30.0, 12.0, 12.0], [20.0, 10.0, 15.0]]
    for t, q in enumerate(qs):
        for i in range(3):
            b.load(i, t, q[i], p[i])
    b.close()
    run = analysis.load_run(tmp_path / 'f')
    met = analysis.metrics(run)
    for t, q in enumerate(qs):
        x = np.array(q) / p
        xbar = sum(q) / sum(p)
        assert met['xbar'][t] == pytest.approx(xbar)
        assert met['err'][t] == pytest.approx(math.sqrt(np.mean((x - xbar) ** 2)))
        assert met['max_dev'][t] == pytest.approx(np.max(np.abs(x - xbar)))
    led = analysis.ledger(run)
    assert led['kind'] == 'work'


def test_missing_ticks_are_counted_and_filled(tmp_path):
    b = Synth(tmp_path / 'f', FLUID, mode='paper')
    b.control(3)
    for t in range(3):
        for i in range(3):
            if (i, t) != (1, 1):
                b.load(i, t, 10.0 + t, 1.0)
    b.close()
    run = analysis.load_run(tmp_path / 'f')
    assert run.missing_ticks == 1 and run.missing_per_agent == [0, 1, 0]
    assert math.isnan(run.loads['queue_length'][1, 1])
    assert run.filled('queue_length')[1, 1] == 10.0
    assert any('no LoadStamped' in w for w in run.warnings)


def test_delay_histogram_estimate(tmp_path):
    b = Synth(tmp_path / 'd', FLUID.replace('delay: [1.0]', 'delay: [0.5, 0.3, 0.2]'),
              mode='paper')
    b.control(10)
    delays = [0, 0, 1, 2, 0, 1, 0, 0, 2, 1]
    for t in range(10):
        for i in range(3):
            b.load(i, t, 10.0, 1.0)
        b.write('/lb/agent_0/delay', 'LinkDelay', START_NS + t * TICK_NS, agent_id=0, tick=t,
                neighbors=[1], delay_ticks=[delays[t]])
        b.write('/lb/agent_2/delay', 'LinkDelay', START_NS + t * TICK_NS, agent_id=2, tick=t,
                neighbors=[1], delay_ticks=[0])
    b.close()
    run = analysis.load_run(tmp_path / 'd')
    d = analysis.estimates(run)['delays']
    assert d['samples'] == 20
    assert d['counts'] == [15, 3, 2]
    assert d['p_k'] == pytest.approx([0.75, 0.15, 0.10])
    assert d['observed_max'] == 2 and d['nominal_max'] == 2
    link = next(e for e in d['per_link'] if (e['source'], e['target']) == (1, 0))
    assert link['counts'] == [5, 3, 2]
    scen = analysis.estimated_scenario(run, analysis.estimates(run))
    assert scen.measurement.delay_probabilities == pytest.approx((0.75, 0.15, 0.10))


def test_cli_writes_the_report_and_json(tmp_path, jobs_bag, capsys):
    path, _ = jobs_bag
    out = tmp_path / 'out'
    assert cli([str(path), '--out', str(out), '--json', '--eps', '0.5']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['ledger']['balanced'] is True
    assert data['compare']['eps'] == [0.5]
    for name in ('report.md', 'report.html', 'numbers.json', 'trajectories.png', 'err.png',
                 'averaged.png', 'max_dev.png', 'queues.png', 'delays.png'):
        assert (out / name).is_file(), name
    html = (out / 'report.html').read_text()
    assert 'data:image/png;base64,' in html and 'Predicted against measured' in html
    assert cli([str(path), '--compare', str(path), '--out', str(tmp_path / 'cmp')]) == 0
    assert (tmp_path / 'cmp' / 'compare.html').is_file()
    assert 'report:' in capsys.readouterr().out


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith('lb-analyze: ') and '\n' not in err and 'Traceback' not in err
    return err


def test_missing_bag(tmp_path, capsys):
    assert cli([str(tmp_path / 'none')]) == 2
    assert 'no such bag directory' in _err(capsys)


def test_empty_directory(tmp_path, capsys):
    (tmp_path / 'empty').mkdir()
    assert cli([str(tmp_path / 'empty')]) == 2
    assert 'empty directory' in _err(capsys)


def test_foreign_bag(tmp_path, capsys):
    store = bags.typestore()
    with bags.BagWriter(tmp_path / 'foreign', store=store) as w:
        w.add_topic('/chatter', 'std_msgs/msg/String')
        msg = store.types['std_msgs/msg/String'](data='hi')
        w.write('/chatter', store.serialize_cdr(msg, 'std_msgs/msg/String'), 1)
    assert cli([str(tmp_path / 'foreign')]) == 2
    assert 'not an lb_consensus bag' in _err(capsys)


def test_bag_without_scenario(tmp_path, capsys):
    b = Synth(tmp_path / 'noscen')
    b.load(0, 0, 1.0, 1.0)
    b.close()
    assert cli([str(tmp_path / 'noscen')]) == 2
    assert 'no scenario' in _err(capsys)


def _cut_bag(path: Path) -> Path:
    b = Synth(path, FLUID, mode='paper')
    b.control(30)
    for t in range(30):
        for i in range(3):
            b.load(i, t, 10.0 + t, 1.0)
        if t == 19:
            b.w.flush()
    b.close()
    mcap = path / f'{path.name}.mcap'
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) - 300])  # summary and footer gone: a killed recorder
    (path / 'metadata.yaml').unlink()
    return path


def test_truncated_bag_is_reindexed_with_a_warning(tmp_path, capsys):
    run = analysis.load_run(_cut_bag(tmp_path / 'cut'))
    assert run.ticks >= 20 and any('reindexed' in w for w in run.warnings)
    assert cli([str(_cut_bag(tmp_path / 'cut2')), '--out', str(tmp_path / 'o')]) == 0
    err = capsys.readouterr().err
    assert 'warning' in err and 'reindexed' in err


def test_load_run_errors_are_one_line(tmp_path):
    with pytest.raises(AnalysisError) as err:
        analysis.load_run(tmp_path / 'missing')
    assert '\n' not in str(err.value) and str(tmp_path / 'missing') in str(err.value)
