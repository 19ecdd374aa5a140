"""lb-analyze's default output directory."""

from __future__ import annotations

from pathlib import Path

from lb_consensus.cli import analyze


def test_default_out_beside_the_bag(tmp_path):
    bag = tmp_path / 'run1'
    assert analyze.default_out(bag) == tmp_path / 'run1_analysis'
    assert analyze.default_out(bag, 'vs_run2') == tmp_path / 'run1_vs_run2'


def test_default_out_under_runs_when_the_bag_is_read_only(tmp_path, monkeypatch):
    # a bag in a directory we cannot write to (root can write anywhere: os.access is faked);
    # this raised TypeError (Path + str) before
    monkeypatch.setattr(analyze.os, 'access', lambda path, mode: False)
    bag = tmp_path / 'run1'
    assert analyze.default_out(bag) == Path('runs') / 'analysis' / 'run1'
    assert analyze.default_out(bag, 'vs_run2') == Path('runs') / 'analysis' / 'run1_vs_run2'
