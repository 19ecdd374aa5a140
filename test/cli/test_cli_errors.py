"""The one error path of the console scripts: a mistake is one line and 2, a bug a traceback."""

from __future__ import annotations

import os
import subprocess

import pytest

from conftest import VENV_BIN
from lb_consensus.cli.errors import command, DEBUG_ENV, UsageError
from lb_consensus.core.scenario import ScenarioError


def test_a_user_error_is_one_line_and_2(capsys):
    @command('lb-x')
    def main(argv):
        raise ScenarioError("agents.productivity[1]: 0 is not allowed; expected a number > 0")
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err == 'lb-x: agents.productivity[1]: 0 is not allowed; expected a number > 0\n'


def test_a_bug_is_a_traceback_not_a_line():
    @command('lb-x')
    def main(argv):
        return {}['missing']
    with pytest.raises(KeyError):
        main([])


def test_extra_errors_of_a_command_are_user_errors(capsys):
    class CaseError(RuntimeError):
        pass

    @command('lb-x', CaseError)
    def main(argv):
        raise CaseError('case nope is not one of a, b')
    assert main([]) == 2 and capsys.readouterr().err == 'lb-x: case nope is not one of a, b\n'


def test_ctrl_c_is_one_line_and_130(capsys):
    @command('lb-x')
    def main(argv):
        raise KeyboardInterrupt
    assert main([]) == 130 and capsys.readouterr().err == 'lb-x: interrupted\n'


@pytest.mark.parametrize('debug', ['', '1'])
def test_debug_shows_the_traceback_of_a_one_line_error(tmp_path, debug):
    env = dict(os.environ, **{DEBUG_ENV: debug})
    proc = subprocess.run([str(VENV_BIN / 'lb-theory'), str(tmp_path / 'none.yaml')], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines[-1].startswith('lb-theory: ') and 'none.yaml' in lines[-1]
    if debug:
        assert lines[0] == 'Traceback (most recent call last):' and 'ScenarioError' in \
            proc.stderr
    else:
        assert len(lines) == 1


@pytest.mark.parametrize('tool, args', [
    ('lb-theory', ['--eps', '-1', 'config.yaml']),
    ('lb-sim', ['--replicas', '0', 'config.yaml']),
    ('lb-analyze', []),
    ('lb-bag', ['merge', 'out']),
    ('lb-paper', ['--nope']),
    ('lb-launch', ['--nope']),
    ('lb-faults', ['--nope']),
    ('lb-demo-exchange', ['--agents', '1']),
])
def test_every_command_refuses_a_bad_argument_in_one_line(tool, args):
    proc = subprocess.run([str(VENV_BIN / tool), *args], capture_output=True, text=True,
                          timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith(f'{tool}: '), \
        proc.stderr


def test_usage_error_is_the_parser_error():
    from lb_consensus.cli.errors import Parser
    with pytest.raises(UsageError, match='unrecognized arguments: --nope'):
        Parser(prog='lb-x').parse_args(['--nope'])
