"""Fuzzed scenario files through the command-line tools: one line and exit 2, never a traceback."""

from __future__ import annotations

import contextlib
import copy
import io

from hypothesis import given, HealthCheck, settings, strategies as st
import yaml

from conftest import REPO
from lb_consensus.cli import sim as sim_cli, theory as theory_cli

SIX = yaml.safe_load((REPO / 'config' / 'six_node.yaml').read_text())
TRIED = {'count': 0}

_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 50) | st.floats(-2, 1e4)
    | st.sampled_from([float('nan'), float('inf')])
    | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                               max_size=3),
    max_leaves=10)
_paths = st.sampled_from([
    ('agents', 'productivity'), ('agents', 'initial_queue'), ('links', 'edges'),
    ('links', 'kind'), ('protocol', 'step'), ('protocol', 'weights'), ('protocol', 'mode'),
    ('measurement', 'delay'), ('measurement', 'sigma'), ('measurement', 'noise'),
    ('arrivals',), ('ticks',), ('seed',), ('name',), ('agents',), ('links',)])


def _run(main, argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=_paths, value=_values, raw_text=st.booleans())
def test_fuzzed_scenarios_never_raise(tmp_path, path, value, raw_text):
    doc = copy.deepcopy(SIX)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    doc['ticks'] = 5 if path != ('ticks',) else value
    text = yaml.safe_dump(doc) if not raw_text else yaml.safe_dump(doc)[:-7] + ': [\n'
    f = tmp_path / 'fuzz.yaml'
    f.write_text(text)
    TRIED['count'] += 1
    for main, extra in ((theory_cli.main, ['--json']),
                        (sim_cli.main, ['--json', '--out', str(tmp_path / 'out')])):
        code, err = _run(main, [str(f), *extra])
        assert code in (0, 2), (main.__module__, code, err)
        assert 'Traceback' not in err
        if code == 2:
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert len(lines) == 1 and lines[0].startswith(('lb-theory:', 'lb-sim:')), err
