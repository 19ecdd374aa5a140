"""The fault scenarios of ``lb-faults`` over real DDS, shortened: no job lost or doubled.

Each case runs real processes (lb-launch; the partition: two launchers in two network
namespaces), then the job ledger of its bag. ``make faults`` runs the same cases longer and
prints the table. (Agent 3 killed and restarted, and 30 % loss and duplication, are also in
test_analyze_launch.py.)
"""

from __future__ import annotations

import os

import pytest

from conftest import REPO
from lb_consensus.cli import faults

pytestmark = pytest.mark.ros

CONFIG = REPO / 'config' / 'faults_six_node.yaml'
# 200 ticks, the fault at tick 60: measured here, the jobs-mode network is back in
# eps-consensus 5-40 ticks after a restart or a heal (slower than the averaged model's ~12),
# and a restarted process of three agents takes ~30 ticks to come back, so >= 100 ticks remain
SHORT = dict(duration=20.0, fault_at=60, fault_ticks=50, eps=8.0)


def _run(case: str, tmp_path, ros_env, **changes) -> dict:
    r = faults.run_case(case, tmp_path, config=CONFIG, env=ros_env, **{**SHORT, **changes})
    assert 'skipped' not in r, r
    assert r['lost'] == 0 and r['duplicated'] == 0, r['problems']
    assert r['ledger_balanced'], r['problems']
    # complete but for this: an agent SIGKILLed without restart may die with the ArrivalAck
    # of a batch it had applied (and journaled) still unsent; the ledger infers that ack from
    # its queue (seen once with both cores busy). No transfer or batch may be missing.
    dead_ack = case == 'kill_no_restart' and r['messages_missing'] == 0
    assert r['bag_complete'] or dead_ack, (r['arrival_acks_inferred'], r['problems'])
    assert r['jobs_injected'] == r['completed'] + r['queued'] + r['in_flight']
    return r


def test_job_source_killed_mid_stream_resumes_without_emitting_a_job_twice(tmp_path, ros_env):
    r = _run('source_restart', tmp_path, ros_env)
    src = r['source']
    assert src['skipped_jobs'] == 0 and src['jobs_under_two_batch_ids'] == 0, src
    assert src['jobs_emitted'] >= src['jobs_due'] > 0
    assert r['fault_end_tick'] > r['fault_tick']  # it was down, then restored from its journal
    log = (tmp_path / 'source_restart' / 'bag.logs' / 'job_source.log').read_text()
    assert 'restored from' in log


def test_agent_killed_without_restart_keeps_its_jobs_in_its_journal(tmp_path, ros_env):
    r = _run('kill_no_restart', tmp_path, ros_env)
    # the bag's ledger holds agent 3's jobs as queued there; its journal has them
    assert r['held_by_dead_journal'] > 0 and r['journal_matches_bag'], r['dead_journal']
    assert r['dead_journal']['tick'] >= r['fault_tick'] - 2
    # the others kept balancing among themselves
    assert r['ticks_back_to_eps'] is not None, r


def test_a_process_of_three_agents_killed_and_restarted(tmp_path, ros_env):
    r = _run('host_kill_restart', tmp_path, ros_env)
    assert r['missing_agent_ticks'] >= 3  # the gap of the three agents shows in the bag
    assert r['fault_end_tick'] > r['fault_tick']
    assert r['ticks_back_to_eps'] is not None, r


@pytest.mark.skipif(faults.netns_available() is not None,
                    reason=f'partition needs network namespaces: {faults.netns_available()}')
def test_partition_each_side_balances_and_the_whole_heals(tmp_path, ros_env):
    # the two sides drift apart for 50 ticks: 130 ticks after the heal (measured: back in
    # 13-30 ticks, once never within the 46 ticks a 16 s run left)
    r = _run('partition', tmp_path, ros_env, duration=24.0)
    part = r['partition']
    # cut off, host 0 takes in more work than it serves and host 1 less: the whole network
    # drifts apart while each side stays balanced within itself (host 0 less tightly: its
    # agents 1 and 2 hear no one on their side, agent 0 hears them over p = 0.5 links)
    for side in ('host_0', 'host_1'):
        assert part[side]['err_within_while_cut'] <= 0.6 * part[side]['err_whole_while_cut'], \
            part
    assert part['host_1']['err_within_while_cut'] <= r['eps'], part
    assert r['ticks_back_to_eps'] is not None, r
    assert (tmp_path / 'partition' / 'bag_a').is_dir()
    assert (tmp_path / 'partition' / 'bag_b').is_dir()
    assert not [ns for ns in os.listdir('/run/netns') if ns.startswith('lbf')] \
        if os.path.isdir('/run/netns') else True  # the namespaces are gone
