"""lb-launch --replicas R: R independent runs (seeds s, s + 1, ...) in their own DDS domains,
an ensemble.json that lists their bags; --seed S for one run; the refusals (no ROS)."""

from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest
import yaml

from conftest import reaped, REPO, VENV_BIN
from lb_consensus.cli import launch, replicas

SIX = str(REPO / 'config' / 'six_node.yaml')


def _run(argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = launch.main(argv)
    return code, err.getvalue()


@pytest.mark.parametrize('argv, needle', [
    (['--replicas', '0'], '--replicas: 0 is not allowed; give R >= 1'),
    (['--replicas', '-2'], '--replicas: -2 is not allowed'),
    (['--replicas', '2', '--parallel', '0'], '--parallel: 0 is not allowed; give K in [1, 233]'),
    (['--replicas', '2', '--parallel', '234'], '--parallel: 234 is not allowed'),
    (['--parallel', '2'], '--parallel: 2 given without --replicas'),
    (['--replicas', '2', '--kill', 'agent_1@3'], '--kill agent_1@3: not with --replicas'),
    (['--replicas', '2', '--hosts', '2', '--agents', '0-2'], '--hosts 2: not with --replicas'),
    (['--replicas', '2', '--secondary', '--agents', '0-2'], '--secondary: not with --replicas'),
    (['--replicas', '2', '--agents', '0-2'], '--agents 0-2: not with --replicas'),
    (['--replicas', '2', '--duration', '-1'], '--duration: -1.0 is not > 0'),
    (['--seed', '-1'], '--seed: -1 is not an integer >= 0'),
    (['--replicas', '2', '--seed', 'x'], "--seed: invalid int value: 'x'"),
])
def test_bad_replica_options_are_one_line(tmp_path, argv, needle):
    code, err = _run([SIX, '--bag', str(tmp_path / 'ens'), *argv])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith('lb-launch: ') and needle in lines[0], err
    assert not (tmp_path / 'ens').exists()  # nothing was started


def test_replicas_need_a_bag_and_a_domain_base(tmp_path, monkeypatch):
    code, err = _run([SIX, '--replicas', '2'])
    assert code == 2 and '--replicas: 2 needs --bag DIR' in err, err
    code, err = _run([SIX, '--ledger'])
    assert code == 2 and '--ledger: needs --bag' in err, err
    monkeypatch.setenv('ROS_DOMAIN_ID', '233')
    code, err = _run([SIX, '--replicas', '2', '--bag', str(tmp_path / 'ens')])
    assert code == 2 and "ROS_DOMAIN_ID: '233' is not a DDS domain id in [0, 232]" in err, err
    (tmp_path / 'ens').mkdir()
    monkeypatch.setenv('ROS_DOMAIN_ID', '120')
    code, err = _run([SIX, '--replicas', '2', '--bag', str(tmp_path / 'ens')])
    assert code == 2 and 'exists already' in err, err


def test_each_replica_gets_the_options_as_given():
    """Every option but the replica's own (bag, seed, ledger, replicas, parallel) goes on."""
    parser = launch.options()
    given = [SIX, '--mode', 'jobs', '--duration', '7.5', '--tick-period', '0.2',
             '--no-redistribution', '--agents-per-process', '3', '--params-file', 'a.yaml',
             '--params-file', 'b.yaml', '--restart', '--fault-drop', '0.1', '--namespace',
             '/ns', '--discovery-timeout', '40']
    args = parser.parse_args([*given, '--replicas', '4', '--parallel', '2', '--seed', '9',
                              '--bag', 'out'])
    passed = replicas.passed_on(parser, args)
    again = parser.parse_args([SIX, *passed])
    assert vars(again) == {**vars(args), 'replicas': None, 'parallel': None, 'seed': None,
                           'bag': None}
    assert replicas.passed_on(parser, parser.parse_args([SIX])) == []


def test_seeded_text_changes_the_seed_line_only():
    text = (REPO / 'config' / 'six_node.yaml').read_text()
    new = launch.seeded_text(text, 45, 'six_node.yaml')
    assert new.splitlines()[0].startswith('# lb-launch --seed 45')
    assert yaml.safe_load(new) == {**yaml.safe_load(text), 'seed': 45}
    changed = [ln for ln in new.splitlines()[1:] if ln not in text.splitlines()]
    assert changed == ['seed: 45']  # the comments and the rest as they were
    added = launch.seeded_text('name: x\nticks: 3', 2)
    assert yaml.safe_load(added) == {'name': 'x', 'ticks': 3, 'seed': 2}
    flow = launch.seeded_text('{name: x, seed: 1}', 5)  # no seed line: dumped again
    assert yaml.safe_load(flow) == {'name': 'x', 'seed': 5}


def test_default_parallel_fits_the_cpus():
    six = 6 + 5  # six load_agent processes, 4 nodes and the replica's lb-launch
    assert replicas.default_parallel(six, 0.1, cpus=2) == 1  # measured: 2 make ticks late
    hosted = 1 + 5  # --agents-per-process 6
    assert replicas.default_parallel(hosted, 0.1, cpus=2) == 2  # measured: 2 do not
    assert replicas.default_parallel(six, 0.1, cpus=16) == 9
    assert replicas.default_parallel(six, 1.0, cpus=16) > replicas.default_parallel(
        six, 0.1, cpus=16)
    assert replicas.default_parallel(1000, 0.01, cpus=1) == 1


def _ensemble(bag: Path) -> dict:
    return json.loads((bag / 'ensemble.json').read_text())


@pytest.mark.ros
@pytest.mark.timeout(300)
def test_two_replicas_at_once_differ_and_each_ledger_balances(ros_env, domain_id, tmp_path):
    from lb_consensus.analysis.ledger import ledger
    from lb_consensus.analysis.run import load_run
    from lb_consensus.core.scenario import load_scenario
    import numpy as np

    out = tmp_path / 'ens'
    proc = subprocess.run([str(VENV_BIN / 'lb-launch'), SIX, '--mode', 'jobs', '--replicas',
                           '2', '--parallel', '2', '--duration', '6', '--tick-period', '0.1',
                           '--bag', str(out)], env=ros_env, capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    seed = load_scenario(SIX).seed
    ens = _ensemble(out)
    assert ens['bags'] == ['replica_000', 'replica_001'] and ens['replicas'] == 2
    assert ens['seeds'] == [seed, seed + 1] and ens['mode'] == 'jobs' and ens['ticks'] == 60
    runs = ens['runs']
    assert [r['domain'] for r in runs] == [domain_id, domain_id + 1]
    assert [r['exit_code'] for r in runs] == [0, 0]
    assert all(r['ledger_balanced'] and r['late_phases'] is not None for r in runs), runs
    loaded = []
    for r in runs:
        run = load_run(out / r['bag'])
        assert run.scenario.seed == r['seed'] and run.mode == 'jobs'
        led = ledger(run)
        assert led['kind'] == 'jobs' and led['balanced'], led['problems'][:3]
        loaded.append(run)
        assert f"replica {r['replica']}/2 (seed {r['seed']}, domain {r['domain']}): done" \
            in proc.stdout
    a, b = loaded
    assert a.ticks >= 60 and b.ticks >= 60
    # other seeds, other links: the open links and the queues differ at some tick
    links = [set(zip(x.topo_tick.tolist(), x.topo_src.tolist(), x.topo_dst.tolist()))
             for x in loaded]
    assert links[0] != links[1]
    t = min(a.ticks, b.ticks)
    qa, qb = a.loads['queue_length'][:t], b.loads['queue_length'][:t]
    assert not np.allclose(qa, qb, equal_nan=True)
    assert 'replicas: 2 done, 0 running, 0 waiting' in proc.stdout


@pytest.mark.ros
@pytest.mark.timeout(200)
def test_seed_option_records_that_seed(ros_env, tmp_path):
    from lb_consensus.analysis.run import load_run

    bag = tmp_path / 'bag'
    proc = subprocess.run([str(VENV_BIN / 'lb-launch'), SIX, '--mode', 'jobs', '--seed', '7',
                           '--duration', '3', '--ledger', '--bag', str(bag)], env=ros_env,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert ', seed 7, ' in proc.stdout.splitlines()[0]
    assert 'lb-launch: ledger balanced' in proc.stdout
    assert load_run(bag).scenario.seed == 7
    derived = tmp_path / 'bag.logs' / 'scenario.yaml'
    assert yaml.safe_load(derived.read_text()) == {
        **yaml.safe_load(Path(SIX).read_text()), 'seed': 7}
    assert json.loads((tmp_path / 'bag.logs' / 'ledger.json').read_text())['balanced']


def _processes_naming(text: str) -> list[int]:
    """The pids of the processes whose command line mentions ``text``."""
    pids = []
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmd = (entry / 'cmdline').read_bytes().decode(errors='replace')
            except OSError:
                continue
            if text in cmd:
                pids.append(int(entry.name))
    return pids


@pytest.mark.ros
@pytest.mark.timeout(300)
def test_sigterm_stops_every_running_replica(ros_env, tmp_path):
    out = tmp_path / 'ens'
    with reaped(subprocess.Popen(
            [sys.executable, '-m', 'lb_consensus.cli.launch', SIX, '--mode', 'jobs',
             '--replicas', '3', '--parallel', '2', '--duration', '120', '--bag', str(out)],
            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)) as proc:
        # until both replicas tick (each one's own progress: its lb-launch.log)
        deadline = time.monotonic() + 200
        logs = [out / f'replica_00{k}.logs' / 'lb-launch.log' for k in (0, 1)]
        while not all(p.exists() and 'started the run' in p.read_text() for p in logs):
            assert proc.poll() is None and time.monotonic() < deadline, 'the replicas started'
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=150)
    assert proc.returncode == 130, text[-3000:]
    runs = _ensemble(out)['runs']
    assert [r['exit_code'] for r in runs] == [130, 130, None], runs
    assert _ensemble(out)['bags'] == []  # no replica ran to its end
    assert 'stopped replica(s) 0, 1' in text and 'not started: 2' in text, text[-2000:]
    from lb_consensus import bags
    for k in (0, 1):
        assert bags.is_complete(out / f'replica_00{k}')  # each closed its bag
    assert not (out / 'replica_002').exists()
    assert _processes_naming(str(out)) == []  # every node of every replica is gone
