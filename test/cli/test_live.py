"""The live view of a run (cli/live.py) on DiagnosticStatus messages built here: parsing,
progress, the progress line and its printer, the lb-top screen. Pure: no DDS."""

from __future__ import annotations

import io

import pytest

diagnostic_msgs = pytest.importorskip('diagnostic_msgs.msg')
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402

from lb_consensus.cli.live import AgentStatus, LiveView, parse_status, Progress, \
    progress_line, ProgressPrinter, render, STALE_AFTER_S  # noqa: E402


def status(agent: int, ns: str = '', level: bytes = DiagnosticStatus.OK, message: str = 'ok',
           **values: object) -> DiagnosticStatus:
    """An agent's status as the agents publish it (values as text)."""
    base = {'agent': agent, 'state': 'running', 'tick': 10, 'ticks': 400,
            'queue': 4.0 * (agent + 1), 'load': 2.0 * (agent + 1), 'productivity': 2.0,
            'jobs_queued': 0, 'jobs_completed': 0, 'work_completed': 0.0,
            'work_received': 0.0, 'work_sent': 0.0, 'late_phases': 0, 'phases': 10,
            'late_phases_total': 0, 'latency_p99_ms': '', 'journal': 'none',
            'redistribution': 'true', 'window_s': 10.0}
    base.update(values)
    text = {k: (repr(v) if isinstance(v, float) else str(v)) for k, v in base.items()}
    return DiagnosticStatus(level=level, name=f'{ns}/load_agent_{agent}', message=message,
                            hardware_id=f'agent_{agent}',
                            values=[KeyValue(key=k, value=v) for k, v in text.items()])


def array(*statuses: DiagnosticStatus, stamp: float = 0.0) -> DiagnosticArray:
    msg = DiagnosticArray(status=list(statuses))
    msg.header.stamp.sec = int(stamp)
    msg.header.stamp.nanosec = int(round((stamp - int(stamp)) * 1e9))
    return msg


def test_parse_status_reads_an_agents_status_with_numbers():
    s = parse_status(status(3, ns='/run_a', level=DiagnosticStatus.WARN,
                            message='late phases 2/10; queue growing', queue=12.5, tick=120))
    assert isinstance(s, AgentStatus)
    assert (s.agent, s.name, s.namespace) == (3, '/run_a/load_agent_3', '/run_a')
    assert (s.level, s.message) == ('WARN', 'late phases 2/10; queue growing')
    assert s.values['queue'] == 12.5 and s.values['tick'] == 120 and s.tick == 120
    assert isinstance(s.values['tick'], int)
    # text stays text: a state, a flag, an empty latency
    assert s.state == 'running' and s.values['redistribution'] == 'true'
    assert s.values['latency_p99_ms'] == '' and s.number('latency_p99_ms') is None
    assert s.number('absent', 7.0) == 7.0
    assert parse_status(status(0)).namespace == ''  # /load_agent_0: the root namespace
    assert hash(s) == hash(s)  # frozen: usable as a key


@pytest.mark.parametrize('hardware_id', ['', 'cpu0', 'agent_', 'agent_x', 'agent_3b',
                                         'job_source'])
def test_parse_status_is_none_for_a_status_not_an_agents(hardware_id):
    assert parse_status(DiagnosticStatus(name='/x', hardware_id=hardware_id)) is None


def test_parse_status_tolerates_missing_fields():
    s = parse_status(DiagnosticStatus(hardware_id='agent_7'))
    assert s is not None and (s.agent, s.name, s.namespace, s.level) == (7, '', '', 'OK')
    assert s.values == {} and s.tick is None and s.state == ''
    assert parse_status(DiagnosticStatus(hardware_id='agent_1', level=b'\x02')).level == 'ERROR'
    assert parse_status(DiagnosticStatus(hardware_id='agent_1', level=b'\x03')).level == 'STALE'
    assert parse_status(object()) is None


def test_view_keeps_the_newest_status_of_its_namespace_only():
    view = LiveView(None)
    view.receive(array(status(2), status(0), status(1, ns='/run_a'),
                       DiagnosticStatus(name='/cpu', hardware_id='cpu0')), now=0.0)
    view.receive(array(status(2, queue=99.0)), now=1.0)
    assert [s.agent for s in view.agents()] == [0, 2]
    assert view.agents()[1].number('queue') == 99.0
    other = LiveView(None, namespace='run_a')  # like lb-launch: /run_a
    other.receive(array(status(2), status(1, ns='/run_a'), status(4, ns='/run_a/sub')),
                  now=0.0)
    assert other.namespace == '/run_a' and [s.agent for s in other.agents()] == [1]


def test_flows_are_work_per_second_between_the_two_newest_samples():
    view = LiveView(None)
    view.receive(array(status(0, work_received=10.0, work_sent=4.0), stamp=100.0), now=0.0)
    assert view.flow(0) is None  # one sample
    view.receive(array(status(0, work_received=13.0, work_sent=4.0), stamp=102.0), now=5.0)
    flow = view.flow(0)
    assert flow is not None  # the publisher's stamps (2 s apart), not the arrival times
    assert flow.received == pytest.approx(1.5) and flow.sent == 0.0
    view.receive(array(status(0, work_received=13.0, work_sent=4.0), stamp=102.0), now=5.1)
    assert view.flow(0) == flow  # the same publication again: no new sample
    # without stamps: the arrival times
    view.receive(array(status(0, work_received=14.0, work_sent=6.0)), now=7.0)
    view.receive(array(status(0, work_received=15.0, work_sent=8.0)), now=9.0)
    assert view.flow(0) == pytest.approx((0.5, 1.0))
    view.receive(array(status(0, work_received=1.0, work_sent=0.0)), now=10.0)
    assert view.flow(0) is None  # counters went back: a restarted agent


def test_progress_of_a_run_in_jobs_mode():
    view = LiveView(None)
    view.receive(array(
        status(0, tick=121, load=1.0, jobs_completed=300, jobs_queued=5, work_completed=30.0),
        status(1, tick=120, load=4.21, jobs_completed=500, work_completed=50.0),
        status(2, tick=119, state='done', load=2.0, jobs_completed=12),
        status(3, tick=125, load=3.5, level=DiagnosticStatus.WARN,
               message='late phases 3/10'),
    ), now=10.0)
    p = view.progress(now=10.5)
    assert (p.tick, p.ticks, p.agents, p.jobs) == (120, 400, 4, True)  # least running tick
    assert p.spread == pytest.approx(4.21 - 1.0)
    assert (p.jobs_done, p.work_done) == (812, 80.0)
    assert p.levels == {'OK': 3, 'WARN': 1, 'ERROR': 0, 'STALE': 0}
    assert p.states == {'running': 3, 'done': 1}
    assert progress_line(p) == 'tick 120/400  spread 3.21  jobs done 812  (4 agents; 1 WARN)'


def test_progress_of_a_paper_run_and_of_stale_agents():
    view = LiveView(None)
    view.receive(array(status(0, tick=50, load=1.0, work_completed=7.5, ticks=0),
                       status(1, tick=52, load=1.5, work_completed=2.0, ticks=0)), now=0.0)
    view.receive(array(status(2, tick=90, load=9.0, ticks=0)), now=3.0)
    p = view.progress(now=3.0 + STALE_AFTER_S)  # 0 and 1 are stale: not running any more
    assert (p.tick, p.ticks, p.jobs, p.work_done) == (90, 0, False, 9.5)
    assert p.spread == 0.0 and p.levels['STALE'] == 2
    assert progress_line(p) == 'tick 90  spread 0.00  work done 9.5  (3 agents; 2 STALE)'
    fresh = view.progress(now=3.0)
    assert (fresh.tick, fresh.spread) == (50, 8.0)


def test_progress_line_before_anything_and_before_the_start():
    assert progress_line(LiveView(None).progress()) == \
        'no lb_consensus agent heard on /diagnostics yet'
    view = LiveView(None)
    view.receive(array(status(0, state='waiting', tick=-1), status(1, state='waiting')),
                 now=0.0)
    line = progress_line(view.progress(now=0.0))
    assert line.startswith('waiting for the start  spread 2.00') and line.endswith('(2 agents)')
    one = Progress(tick=3, ticks=9, spread=None, jobs_done=0, work_done=0.0, agents=1,
                   levels={'ERROR': 1}, states={'running': 1})
    assert progress_line(one) == 'tick 3/9  spread -  work done 0.0  (1 agent; 1 ERROR)'


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_progress_printer_rewrites_one_live_line_on_a_terminal():
    out = FakeTty()
    printer = ProgressPrinter(out)
    assert printer.tty
    printer.update('tick 1/4')
    printer.update('tick 2/4')
    printer.message('lb-launch: --kill: SIGKILL agent_1')
    printer.update('tick 3/4')
    printer.finish()
    assert out.getvalue() == ('\rtick 1/4\x1b[K\rtick 2/4\x1b[K'
                              '\r\x1b[Klb-launch: --kill: SIGKILL agent_1\n\rtick 2/4\x1b[K'
                              '\rtick 3/4\x1b[K\n')
    printer.finish()  # no live line: nothing more
    assert out.getvalue().endswith('3/4\x1b[K\n')


def test_progress_printer_prints_a_plain_line_every_few_seconds_otherwise():
    out, clock = io.StringIO(), Clock()
    printer = ProgressPrinter(out, every_s=5.0, clock=clock)
    assert not printer.tty  # a StringIO is not a terminal
    for t, line in [(0.0, 'tick 1'), (1.0, 'tick 2'), (4.9, 'tick 3'), (5.0, 'tick 4'),
                    (6.0, 'tick 4'), (11.0, 'tick 4'), (12.0, 'tick 5'), (13.0, 'tick 6')]:
        clock.t = t
        printer.update(line)
    assert out.getvalue() == 'tick 1\ntick 4\ntick 5\n'  # first at once; changed, >= 5 s
    printer.finish()  # the newest line was not printed yet
    assert out.getvalue() == 'tick 1\ntick 4\ntick 5\ntick 6\n'
    assert '\r' not in out.getvalue() and '\x1b' not in out.getvalue()
    printer.finish()
    assert out.getvalue().count('tick 6') == 1
    forced = io.StringIO()
    ProgressPrinter(forced, tty=True).update('x')
    assert forced.getvalue() == '\rx\x1b[K'


def test_render_shows_a_header_and_a_row_per_agent():
    view = LiveView(None, namespace='/run_a')
    view.receive(array(*[status(i, ns='/run_a', tick=120 + i, queue=10.5 * (i + 1),
                                work_received=3.0 * i, late_phases=i, late_phases_total=2 * i)
                         for i in range(6)], stamp=50.0), now=0.0)
    view.receive(array(status(4, ns='/run_a', level=DiagnosticStatus.WARN,
                              message='late phases 4/10; ' + 'x' * 200, tick=124,
                              queue=52.5, work_received=20.0, work_sent=1.0,
                              late_phases=4, late_phases_total=8),
                       stamp=52.0), now=2.0)
    lines = render(view, width=100, now=2.5, domain=70)
    assert all(len(ln) <= 100 for ln in lines)
    assert lines[0].startswith('lb-top  domain 70  namespace /run_a  6 agents heard')
    assert lines[1].startswith('tick 120/400  spread 10.00  work done 0.0  (6 agents; 1 WARN')
    header = lines[3].split()
    assert header == ['agent', 'tick', 'queue', 'load', 'in/s', 'out/s', 'late', 'level',
                      'message']
    rows = {int(ln.split()[0]): ln.split() for ln in lines[4:]}
    assert sorted(rows) == list(range(6))
    assert rows[0][:6] == ['0', '120', '10.5', '2.00', '-', '-']  # one sample: no flows
    assert rows[4][:9] == ['4', '124', '52.5', '10.00', '4.0', '0.5', '4', '(8)', 'WARN']
    assert rows[4][9:11] == ['late', 'phases'] and lines[4 + 4].endswith('x')  # cut at 100
    later = render(view, width=100, now=0.0 + STALE_AFTER_S + 0.5)
    stale = {int(ln.split()[0]): ln for ln in later[4:]}
    assert 'STALE' in stale[0] and 'last heard 4 s ago: ok' in stale[0]
    assert 'STALE' not in stale[4] and 'WARN' in stale[4]
    assert 'STALE' in later[1]


def test_render_before_any_agent_and_on_a_short_screen():
    view = LiveView(None)
    lines = render(view, width=80, now=0.0)
    assert 'namespace /' in lines[0] and '0 agents heard' in lines[0]
    assert lines[-1].startswith('waiting for lb_consensus agents of namespace /')
    view.receive(array(*[status(i) for i in range(10)]), now=0.0)
    short = render(view, width=80, now=0.0, height=8)
    assert len(short) == 8 and short[-1].startswith('... 7 more agents')


def test_progress_tolerates_text_and_nan_where_numbers_should_be():
    view = LiveView(None)
    view.receive(array(status(0, ticks='nan', tick='inf', jobs_completed='x', load='nan'),
                       status(1, tick=5, load=1.0, jobs_completed=2)), now=0.0)
    p = view.progress(now=0.0)
    assert (p.tick, p.ticks, p.jobs_done, p.spread) == (5, 400, 2, 0.0)
    assert len(render(view, now=0.0)) == 6
