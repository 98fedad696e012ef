"""A flag shared by several command lines means the same thing in each."""

from __future__ import annotations

import json
import re

import pytest

from goalnet_jax import evaluate, export, inference, predict, visualize

import helpers

CLIS = {'predict': predict.main, 'evaluate': evaluate.main, 'export': export.main,
        'visualize': visualize.main}


def _help(name: str, capsys) -> str:
  with pytest.raises(SystemExit):
    CLIS[name](['--help'])
  return capsys.readouterr().out


def _flag_help(text: str, flag: str) -> str:
  """What --help says of ``flag`` (its entry of the options list, whitespace collapsed: argparse
  wraps lines)."""
  entries = [' '.join(e.split()) for e in re.split(r'\n(?=  -)', text)]
  found = [e for e in entries if e.startswith(f'{flag} ')]
  assert len(found) == 1, (flag, text)
  return found[0]


def test_decode_chunk_is_at_most_n_goals_per_call(tmp_path, capsys):
  assert inference.decode_chunk_of(20, None) is None
  assert inference.decode_chunk_of(20, 20) is None and inference.decode_chunk_of(20, 32) is None
  assert inference.decode_chunk_of(20, 4) == 4 and inference.decode_chunk_of(20, 6) == 2
  assert inference.decode_chunk_of(4, 3) == 1
  texts = {name: _flag_help(_help(name, capsys), '--decode-chunk')
           for name in ('predict', 'evaluate', 'export')}
  for text in texts.values():
    assert text.startswith('--decode-chunk DECODE_CHUNK at most this many goals per '
                           'trajectory-decoder call'), text
    assert 'gcd(K, CHUNK)' in text
  # A chunk that does not divide K is taken (gcd) everywhere; a chunk below 1 nowhere.
  workdir = helpers.make_workdir(tmp_path / 'workdir')
  path = tmp_path / 'chunked.jaxexport'
  assert export.main(['--checkpoint', str(workdir), '--out', str(path), '--num-samples', '4',
                      '--decode-chunk', '3']) == 0
  assert json.loads(path.read_bytes().partition(b'\n')[0])['num_samples'] == 4
  tracks = tmp_path / 'tracks.json'
  tracks.write_text(json.dumps({'image_size': list(helpers.TINY_IMAGE_SIZE), 'tracks': []}))
  capsys.readouterr()
  assert predict.main(['--checkpoint', str(workdir), '--input', str(tracks), '--output',
                       str(tmp_path / 'o.json'), '--decode-chunk', '0']) == 2
  assert evaluate.main(['--baseline', 'cv', '--decode-chunk', '0']) == 2
  assert export.main(['--checkpoint', str(workdir), '--output', str(path),
                      '--decode-chunk', '0']) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  assert lines == ['error: --decode-chunk must be >= 1, got 0'] * 3


def test_ttst_threshold_and_seed_say_the_same_everywhere(capsys):
  texts = {name: _help(name, capsys) for name in CLIS}
  for name, text in texts.items():
    assert "never sample goal pixels below this times the map's maximum" in _flag_help(
        text, '--ttst-threshold'), name
  # --seed: one rule everywhere (predict, evaluate and visualize draw the same futures for a
  # window), named the same way in every help text.
  for name in ('predict', 'evaluate', 'visualize'):
    assert 'sampling.prediction_seeds(SEED, [' in _flag_help(texts[name], '--seed'), name
  assert visualize.main(['--checkpoint', 'unused', '--ttst-threshold', '1.5',
                         '--out-dir', 'unused']) == 2
  assert capsys.readouterr().err.strip() == 'error: --ttst-threshold must be in [0, 1), got 1.5'
