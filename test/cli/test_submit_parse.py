"""lb-submit's pure parts, without ROS: the input lines, the answers and results it counts, the
round robin over the agents, the summary's numbers and text, the errors before any DDS."""

from __future__ import annotations

import base64
import json
import subprocess
import sys

import pytest

from conftest import REPO
from lb_consensus.cli.submit import AgentRing, Job, LineError, parse_agents, parse_line, \
    percentile, read_jobs, reason_of, render, Result, summarize, Tally
from lb_consensus.cli.errors import UsageError
from lb_consensus.core.realjobs import REASONS


def test_a_line_is_a_job():
    assert parse_line('{"key": "k1", "cost": 2.5, "payload": "text"}', 3) == \
        Job(3, 'k1', 2.5, b'text')
    assert parse_line('  {"key": "k2"}  ', 4) == Job(4, 'k2', None, b'')
    assert parse_line('{"key": "k3", "cost": null, "payload": "é"}', 1) == \
        Job(1, 'k3', None, 'é'.encode())
    raw = bytes(range(256))
    line = json.dumps({'key': 'b', 'cost': 7, 'payload_b64': base64.b64encode(raw).decode()})
    job = parse_line(line, 9)
    assert job == Job(9, 'b', 7.0, raw) and isinstance(job.cost, float)


@pytest.mark.parametrize('text', ['', '   ', '# a comment', '  # {"key": "x"}'])
def test_blank_and_comment_lines_are_skipped(text):
    assert parse_line(text, 1) is None


@pytest.mark.parametrize('text, message', [
    ('{"key": "k", "cost": "x"}', "line 7: cost: 'x' is not allowed; expected a number > 0"),
    ('{"key": "k", "cost": -1}', 'line 7: cost: -1 is not allowed; expected a number > 0'),
    ('{"key": "k", "cost": 0}', 'line 7: cost: 0 is not allowed; expected a number > 0'),
    ('{"key": "k", "cost": NaN}', 'line 7: cost: nan is not allowed; expected a number > 0'),
    ('{"key": "k", "cost": Infinity}', 'line 7: cost: inf is not allowed'),
    ('{"key": "k", "cost": true}', 'line 7: cost: True is not allowed'),
    ('{"cost": 1}', 'line 7: key: missing; expected a string of 1..256 characters'),
    ('{"key": ""}', "line 7: key: '' is not allowed; expected a string of 1..256"),
    ('{"key": 5}', 'line 7: key: 5 is not allowed'),
    ('{"key": "' + 'x' * 257 + '"}', 'line 7: key: '),
    ('{"key": "k", "payload": 5}', 'line 7: payload: 5 is not allowed; expected a string'),
    ('{"key": "k", "payload_b64": "%%%"}', "line 7: payload_b64: '%%%' is not allowed; "
     'expected base64 text'),
    ('{"key": "k", "payload": "a", "payload_b64": "YQ=="}',
     'line 7: payload_b64: given with payload; expected one of them'),
    ('{"key": "k", "prio": 1}', 'line 7: prio: not a field; expected key, cost, payload or '
     'payload_b64'),
    ('[1, 2]', 'line 7: [1, 2] is not allowed; expected an object like {"key": "k1"'),
    ('{"key": "k",', 'line 7: not JSON ('),
])
def test_a_malformed_line_is_one_line_naming_the_field(text, message):
    with pytest.raises(LineError) as err:
        parse_line(text, 7)
    assert str(err.value).startswith(message)
    assert '\n' not in str(err.value)


def test_read_jobs_keeps_the_good_lines_and_reports_the_rest():
    lines = ['# jobs', '{"key": "a", "cost": 1}', '', '{"key": "b", "cost": "x"}',
             '{"key": "c"}', '{"key": "a", "cost": 2}', 'nonsense']
    jobs, errors, count = read_jobs(lines)
    assert [(j.key, j.line) for j in jobs] == [('a', 2), ('c', 5)]
    assert count == 5  # the job lines, not the blank and comment ones
    assert [e.split(':')[0] for e in errors] == ['line 4', 'line 6', 'line 7']
    assert "key: 'a' is repeated (line 2)" in errors[1]


def test_reasons_are_grouped_by_their_first_words():
    assert reason_of("duplicate key: 'k' was accepted before") == 'duplicate key'
    assert reason_of('queue full (work): 9 + 2 work units; at most 10') == 'queue full (work)'
    for reason in REASONS:
        assert reason_of(reason + ': whatever') == reason
    assert reason_of('something new: x') == 'something new'
    assert reason_of('') == 'unknown'


def test_parse_agents():
    assert parse_agents('5,0, 3,3') == [0, 3, 5]
    for bad in ('', '1,x', '-1', '1,,2'):
        with pytest.raises(UsageError, match='--agents: .* is not allowed; expected agent ids'):
            parse_agents(bad)


def test_the_ring_goes_round_and_passes_over_the_silent():
    ring = AgentRing([3, 0, 5])
    assert [ring.order()[0] for _ in range(4)] == [0, 3, 5, 0]
    assert ring.order() == [3, 5, 0] * 2  # every agent twice
    ring.lost(3)
    assert ring.order() == [5, 0, 3] * 2  # the silent one last
    assert ring.order() == [0, 5, 3] * 2
    ring.lost(0)
    ring.lost(5)
    assert sorted(ring.order()[:3]) == [0, 3, 5]  # all silent: all still tried
    ring.answered(3)
    ring.add([7])
    assert ring.order()[:2] in ([3, 7], [7, 3]) and ring.agents == [0, 3, 5, 7]


def test_the_random_spread_draws_every_agent_uniformly_and_is_seeded():
    import random
    from collections import Counter

    firsts = [AgentRing([0, 1, 2, 3, 4, 5], random.Random(3)) for _ in range(2)]
    draws = [[ring.order()[0] for _ in range(6000)] for ring in firsts]
    assert draws[0] == draws[1]  # the same seed, the same agents
    counts = Counter(draws[0])
    assert sorted(counts) == [0, 1, 2, 3, 4, 5]
    assert all(850 < c < 1150 for c in counts.values()), counts  # 1000 each, ~5 sigma
    ring = AgentRing([0, 1, 2], random.Random(1))
    ring.lost(1)
    order = ring.order()
    assert order[2] == 1 and sorted(order[:3]) == [0, 1, 2]  # the silent one still last


def test_answers_count_accepted_refused_and_duplicates_on_a_retry():
    tally = Tally(keys={'a', 'b', 'c', 'd', 'e'})
    tally.answer(['a', 'b', 'c'], [True, False, False], [11, 0, 0],
                 ['', "duplicate key: 'b' was accepted before", 'queue full (jobs): 4 waiting'],
                 retry=False)
    tally.answer(['d', 'e'], [False, False], [0, 0],
                 ["duplicate key: 'd' was accepted before", 'bad cost: nan'], retry=True)
    assert tally.accepted == {'a': 11, 'd': 0} and tally.on_retry == 1
    assert tally.rejected == {'duplicate key': 1, 'queue full (jobs)': 1, 'bad cost': 1}
    assert tally.submitted == 5 and tally.open == {'a', 'd'}
    tally.unanswered(['x', 'y'])
    assert tally.rejected['no answer'] == 2 and tally.submitted == 7


def _res(key: str, status: int = 0, submitted: float = 100.0, finished: float = 101.0):
    return Result(key, status, submitted, finished)


def test_results_count_the_first_success_once_and_the_rest_as_duplicates():
    tally = Tally(keys={'a', 'b', 'c', 'd'})
    tally.first_call = 10.0
    tally.result(_res('a', finished=102.0), now=11.0)  # a result before its answer
    tally.answer(['a', 'b', 'c', 'd'], [True] * 4, [1, 2, 3, 4], [''] * 4, retry=False)
    assert tally.open == {'b', 'c', 'd'}
    tally.result(_res('a', finished=105.0), now=12.0)  # a duplicate
    tally.result(_res('b', status=1), now=13.0)  # failed ...
    tally.result(_res('b', finished=104.0), now=14.0)  # ... then a copy succeeded
    tally.result(_res('c', status=2, finished=100.5), now=15.0)
    tally.result(_res('c', status=0), now=16.0)
    tally.result(_res('zz'), now=17.0)  # not one of ours
    s = summarize(tally, waited=True)
    assert (s['accepted'], s['succeeded'], s['failed'], s['failed_by_status']) == (4, 3, 0, {})
    assert (s['duplicates'], s['waiting'], s['waiting_keys']) == (3, 1, ['d'])
    assert s['makespan_s'] == pytest.approx(16.0 - 10.0)
    assert s['sojourn_p50_s'] == pytest.approx(2.0) and s['sojourn_p95_s'] == \
        pytest.approx(3.8)  # a: 2, b: 4, c: 1
    assert not s['ok'] and s['problems'] == ['1 still waiting']
    tally.result(_res('d', status=2), now=18.0)
    s = summarize(tally, waited=True)
    assert s['failed_by_status'] == {'timed_out': 1} and s['problems'] == ['1 failed']
    assert s['makespan_s'] == pytest.approx(8.0) and 'zz' not in tally.results


def test_the_summary_without_wait_and_its_text():
    tally = Tally(keys={'a', 'b'}, lines=3, malformed=1)
    tally.answer(['a', 'b'], [True, False], [1, 0], ['', 'agent stopping'], retry=False)
    s = summarize(tally, waited=False)
    assert s['succeeded'] is None and s['makespan_s'] is None
    assert s['problems'] == ['1 malformed line', '1 rejected'] and not s['ok']
    text = render(s)
    assert text[0].startswith('jobs          3 lines, 1 malformed, 2 submitted')
    assert 'rejected      1 (agent stopping 1)' in text
    assert text[-1] == 'not ok: 1 malformed line, 1 rejected'
    assert not any(t.startswith('succeeded') for t in text)
    json.dumps(s)  # --json writes it as it is


def test_an_all_good_summary_says_ok():
    tally = Tally(keys={'a'}, lines=1)
    tally.first_call = 1.0
    tally.answer(['a'], [False], [0], ["duplicate key: 'a'"], retry=True)
    tally.result(_res('a'), now=3.5)
    s = summarize(tally, waited=True)
    assert s['ok'] and s['accepted_on_retry'] == 1
    text = render(s)
    assert text[-1] == 'ok' and 'accepted      1 (1 on a retry: duplicate key)' in text
    assert 'makespan      2.500 s' in text and 'sojourn       p50 1.000 s, p95 1.000 s' in text
    assert summarize(tally, waited=True, interrupted=True)['problems'] == ['interrupted']


def test_percentile_interpolates_like_numpy():
    assert percentile([], 50) is None
    assert percentile([3.0], 95) == 3.0
    assert percentile([4.0, 1.0, 2.0, 3.0], 50) == 2.5
    assert percentile(list(map(float, range(101))), 95) == pytest.approx(95.0)
    assert percentile([0.0, 10.0], 95) == pytest.approx(9.5)


def _submit(*args: str, stdin: str = '') -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'lb_consensus.cli.submit', *args], cwd=REPO,
                          input=stdin, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize('args, message', [
    (['/nonexistent/jobs.jsonl'], "No such file or directory: '/nonexistent/jobs.jsonl'"),
    (['--batch', '0'], '--batch: 0 is not allowed; expected an integer >= 1'),
    (['--answer-timeout', '-1'], '--answer-timeout: -1 is not allowed; expected seconds > 0'),
    (['--agents', '1,a'], "--agents: '1,a' is not allowed"),
    (['--namespace', 'a b'], "--namespace: 'a b' is not a ROS namespace"),
])
def test_bad_input_is_one_line_and_exit_code_2(args, message):
    proc = _submit(*args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count('\n') == 1 and proc.stderr.startswith('lb-submit: ')
    assert message in proc.stderr and proc.stdout == ''


def test_an_input_of_only_malformed_lines_sends_nothing():
    proc = _submit('--json', stdin='{"key": ""}\n\n# c\n')
    assert proc.returncode == 1
    assert proc.stderr.startswith("lb-submit: line 1: key: '' is not allowed")
    s = json.loads(proc.stdout)
    assert (s['lines'], s['malformed'], s['submitted'], s['ok']) == (1, 1, 0, False)
    empty = _submit(stdin='# nothing\n')
    assert empty.returncode == 0 and empty.stdout.splitlines()[-1] == 'ok'
