"""benchmarks.profile: the timeline partitions the wall time, and a traced call is attributed."""

from __future__ import annotations

import json

import pytest

from benchmarks import profile


def test_timeline_partitions_the_span_and_counts_queued_calls():
  # Two oneDNN calls, the second queued 1 s behind the first (its event starts at 1, runs
  # from 3); XLA ops at 0-2 and 6-7; nothing runs at 5-6 or 7-8.
  native = [(1.0, 3.0), (1.0, 5.0)]
  xla = [(0.0, 2.0), (6.0, 7.0)]
  line = profile.timeline(native, xla, (0.0, 8.0))
  assert line == pytest.approx({'native_alone': 3.0, 'native_beside_xla': 1.0, 'xla_only': 2.0,
                                'nothing': 2.0, 'native_queued': 2.0})
  assert sum(line[k] for k in ('native_alone', 'native_beside_xla', 'xla_only', 'nothing')) == 8.0


def test_timeline_without_native_calls_is_all_xla_or_nothing():
  line = profile.timeline([], [(0.0, 1.0), (0.5, 2.0)], (0.0, 3.0))
  assert line == pytest.approx({'native_alone': 0.0, 'native_beside_xla': 0.0, 'xla_only': 2.0,
                                'nothing': 1.0, 'native_queued': 0.0})


def test_a_traced_train_step_adds_up_to_its_wall_time(tmp_path):
  assert profile.main(['--case', 'train', '--module', 'trajectory', '--scale', 'tiny',
                       '--batch', '1', '--calls', '2', '--top', '5', '--out',
                       str(tmp_path)]) == 0
  data = json.loads((tmp_path / 'profile.json').read_text())
  line, wall = data['timeline'], data['meta']['wall_s']
  parts = ('native_alone', 'native_beside_xla', 'xla_only', 'nothing')
  assert all(line[k] >= -1e-9 for k in parts + ('native_queued',))
  assert sum(line[k] for k in parts) == pytest.approx(data['span_s'], abs=1e-6)
  assert 0 < data['span_s'] <= wall
  assert data['meta']['calls'] == 2 and data['categories'] and data['ops']
  assert data['meta']['minor_faults_per_call'] >= 0
  text = (tmp_path / 'profile.md').read_text()
  assert '## Timeline: the wall time, split' in text and '(mean of 2 calls)' in text
  assert f"page faults per call (host memory: {data['meta']['host_memory']})" in text


def test_bad_calls_is_a_one_line_error(tmp_path, capsys):
  assert profile.main(['--calls', '0', '--out', str(tmp_path)]) == 2
  assert capsys.readouterr().err.strip() == 'error: --batch and --calls must be >= 1'
