"""A real-job case of ``lb-faults`` run through ``faults.run_case``: ``real_bad_input``.

Real processes (lb-launch with the action executor, a command_worker per agent, lb-submit,
lb-analyze): malformed lines refused by lb-submit with one line each, an oversized payload and
a submission over the agent's bound refused by the agent with the reason, commands not on the
allow-list FAILED with the reason, the rest succeeded, nothing accepted lost. ``make faults``
runs it with the other real cases (a worker and an agent killed, an agent that does not
answer lb-submit).
"""

from __future__ import annotations

import pytest

from lb_consensus.cli import faults, faults_real

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]


def test_bad_input_is_refused_with_reasons_and_nothing_accepted_is_lost(tmp_path, ros_env):
    r = faults.run_case('real_bad_input', tmp_path, config=faults_real.REAL_CONFIG,
                        duration=10.0, fault_at=0, fault_ticks=0, eps=1.0, env=ros_env)
    failed = [k for k, ok in r['checks'].items() if not ok]
    assert r['passed'], (failed, r['problems'], r['refused_by_reason'], r['at_end'])
    _, expect = faults_real.bad_input_lines(tmp_path / 'unused')
    assert r['refused_by_reason'] == {'malformed': 4, **expect['refused']}
    assert [s.split(':')[1].strip() for s in r['malformed_said']] == \
        ['line 1', 'line 2', 'line 3', 'line 4']
    assert r['accepted'] == faults_real.MAX_JOBS and r['lost'] == 0
    assert r['succeeded'] == expect['succeeded'] and r['failed'] == expect['failed']
    assert set(r['failed_reasons']) == {'denied_0', 'denied_1'}
    assert all('is not allowed; allowed: echo' in why for why in r['failed_reasons'].values())
    assert not (tmp_path / 'real_bad_input' / 'touched').exists()  # the touch never ran
    assert r['at_end'] == {'ended': r['accepted'], 'waiting': 0, 'running': 0,
                           'in_transfer': 0}
