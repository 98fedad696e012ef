"""Bad configs and damaged files: one line naming the key or the file, exit code 2, from every
entry point.

Every key of every config file is tried with wrong values through ``config_checks.problems``
(in-process, fast), and so is the ``train`` command line (its flags parsed in a FlagValues of
its own); two processes run as the user runs them, in parallel, because each start costs
seconds.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import pathlib
import re
import shutil
import subprocess
import sys

import jax.numpy as jnp
import pytest

from configs import base
from goalnet_jax import checkpoints, config_checks, config_rules, data_source, evaluate, train
from tests.conftest import REPO_ROOT

import helpers

pytestmark = [
    # Failed restores leave tensorstore reads behind, whose errors reach pytest's unraisable
    # hook (in a command line, checkpoints drops them).
    pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning'),
    # ml_collections' config_flags loads a config file with importlib's load_module().
    pytest.mark.filterwarnings('ignore:the load_module:DeprecationWarning')]
CONFIG_FILES = sorted(p.stem for p in (REPO_ROOT / 'configs').glob('*.py')
                      if p.stem != '__init__')
WRONG_NUMBERS = (0, -1, math.nan, 'x')
WRONG_WORD = 'nosuch'


def _configs():
  return {name: importlib.import_module(f'configs.{name}').get_config()
          for name in CONFIG_FILES}


def _with(fields: dict, key: str, value) -> dict:
  """A deep copy of nested ``fields`` with dotted ``key`` set to ``value``."""
  fields = json.loads(json.dumps(fields))
  *parents, leaf = key.split('.')
  node = fields
  for name in parents:
    node = node[name]
  node[leaf] = value
  return fields


def _wrong_values(rule) -> tuple:
  if isinstance(rule, config_rules.Number):
    return WRONG_NUMBERS
  if isinstance(rule, config_rules.OneOf):
    return (WRONG_WORD, 1)
  if isinstance(rule, config_rules.ListOf):
    return (0, 'x', [-1, math.nan])
  return (0, None) if rule.python_type is bool else (0, True)  # config_rules.Kind


CASES = [(name, key) for name, config in _configs().items()
         for key, _ in config_checks.flat(config)]


def test_every_key_of_every_config_file_has_a_rule_and_the_files_pass():
  for name, config in _configs().items():
    keys = {key for key, _ in config_checks.flat(config)}
    assert keys == set(base.RULES), (name, keys ^ set(base.RULES))
    assert config_checks.problems(config) == [], name


@pytest.mark.parametrize('name, key', CASES, ids=[f'{n}:{k}' for n, k in CASES])
def test_a_wrong_value_of_any_key_is_one_line_naming_it(name, key):
  fields = importlib.import_module(f'configs.{name}').get_config().to_dict()
  rule = base.RULES[key]
  for value in _wrong_values(rule):
    found = config_checks.problems(_with(fields, key, value))
    if rule.allows(value):
      # A value the rule documents as legal (0 for a count that may be 0, -1 for 'all'): at
      # most a combination with another key fails, and it says so.
      assert all(key in line for line in found), (value, found)
      continue
    assert found, (key, value)
    assert found[0] == f'{key}={value!r}: must be {rule.allowed()}', found
    assert '\n' not in found[0]


@pytest.mark.parametrize('changes, line', [
    ({'data.scale': 1e-4},
     'data.scale=0.0001: must leave at least one pixel of the frame (data.image_size='),
    ({'train.lr_schedule': 'cosine', 'train.warmup_steps': 100, 'train.cosine_decay_steps': 50},
     'train.cosine_decay_steps=50: must exceed train.warmup_steps with the cosine schedule'),
    ({'train.best_metric': 'score_cmse', 'train.score_every': 0},
     "train.best_metric='score_cmse': ranks by the score, which needs train.score_every > 0"),
    ({'train.best_metric': 'ema_cmse', 'train.ema_decay': 0.0},
     "train.best_metric='ema_cmse': ranks the moving average, which needs train.ema_decay > 0"),
])
def test_values_that_do_not_work_together_name_both_keys(changes, line):
  fields = base.get_config().to_dict()
  for key, value in changes.items():
    fields = _with(fields, key, value)
  found = config_checks.problems(fields)
  assert len(found) == 1 and found[0].startswith(line), found


def test_partial_configs_and_foreign_keys():
  # A checkpoint's config.json of an older version lacks keys: those present are checked.
  assert config_checks.problems({'data': {'scale': 0.25}, 'model': {'norm': 'none'}}) == []
  assert config_checks.problems({'model': {'sgnet': True}}) == [
      "model.sgnet=True: not a key of this version's configs (configs/base.py)"]
  with pytest.raises(config_checks.ConfigError, match=r'^w/config.json: data.scale=0: must be'):
    config_checks.check({'data': {'scale': 0}}, 'w/config.json')
  config = base.get_config()
  config.train.batch_size = 6
  with pytest.raises(config_checks.ConfigError,
                     match=r'^config: train.batch_size=6: must be divisible by the 4 devices'):
    config_checks.check_devices(config, 4)


def test_evaluate_config_files_and_a_checkpoints_config_json(tmp_path, capsys):
  bad = tmp_path / 'bad.py'
  bad.write_text('from configs import jaad\n\n\ndef get_config():\n  config = jaad.get_config()\n'
                 '  config.train.batch_size = 0\n  return config\n')
  misspelt = tmp_path / 'misspelt.py'
  misspelt.write_text('from configs import jaad\n\n\ndef get_config():\n'
                      '  config = jaad.get_config()\n  config.trian.lr = 1\n  return config\n')
  workdir = helpers.make_workdir(tmp_path / 'workdir', with_bbox=False)
  fields = json.loads((workdir / checkpoints.CONFIG_FILE).read_text())
  # A workdir's config.json is also a config file for --config, e.g. edited to another dtype.
  edited = tmp_path / 'edited.json'
  edited.write_text(json.dumps({**fields, 'model': {**fields['model'], 'dtype': 'bfloat16'}}))
  assert config_checks.load_file(edited).model.dtype == 'bfloat16'
  assert config_checks.load_file(edited).to_dict()['data'].items() >= fields['data'].items()
  text = tmp_path / 'config.txt'
  text.write_text('{}')
  fields['data']['scale'] = -1
  (workdir / checkpoints.CONFIG_FILE).write_text(json.dumps(fields))
  capsys.readouterr()
  for argv in (['--baseline', 'cv', '--config', str(bad)],
               ['--baseline', 'cv', '--config', str(misspelt)],
               ['--baseline', 'cv', '--config', str(tmp_path / 'nosuch.py')],
               ['--baseline', 'cv', '--config', str(text)],
               ['--baseline', 'cv', '--config', str(workdir / checkpoints.CONFIG_FILE)],
               ['--checkpoint', str(workdir)]):
    assert evaluate.main(argv) == 2, argv
  assert capsys.readouterr().err.splitlines() == [
      f'error: {bad}: train.batch_size=0: must be an integer >= 1',
      f'error: {misspelt}: no such key \'trian\' Did you mean "train" instead of "trian"?',
      f'error: {tmp_path / "nosuch.py"}: no such config file',
      f'error: {text}: not a config file (a .py with get_config(), or a .json)',
      f'error: {workdir / checkpoints.CONFIG_FILE}: data.scale=-1: must be a finite number > 0',
      f'error: {workdir / checkpoints.CONFIG_FILE}: data.scale=-1: must be a finite number > 0']


# ------------------------------------------------------------------------------ damaged files


def _array_files(step_folder: pathlib.Path) -> list[pathlib.Path]:
  return sorted(p for p in (step_folder / 'variables').rglob('*')
                if p.is_file() and p.parent.name == 'd')


@pytest.fixture(scope='module')
def model_dir(tmp_path_factory):
  return helpers.make_workdir(tmp_path_factory.mktemp('model') / 'workdir')


@pytest.mark.parametrize('damage', ['truncated', 'deleted', 'no_metadata', 'no_item'])
def test_a_damaged_checkpoint_is_one_line_naming_its_folder(model_dir, tmp_path, damage):
  workdir = tmp_path / 'workdir'
  shutil.copytree(model_dir, workdir)
  step = workdir / checkpoints.BEST_DIR / '1'
  if damage == 'truncated':
    for path in _array_files(step)[:3]:
      os.truncate(path, 10)
  elif damage == 'deleted':
    for path in _array_files(step):
      path.unlink()
  elif damage == 'no_metadata':
    (step / 'variables' / '_METADATA').unlink()
  else:
    shutil.rmtree(step / 'variables')
  with pytest.raises(checkpoints.CheckpointError) as error:
    checkpoints.load_for_inference(workdir)
  message = str(error.value)
  assert message.startswith(f'{step}: cannot be restored, damaged or not this model\'s (')
  assert '\n' not in message and len(message) < 600


def test_another_models_weights_in_the_workdir_are_one_line_naming_a_variable(model_dir,
                                                                             tmp_path):
  workdir = tmp_path / 'workdir'
  shutil.copytree(model_dir, workdir)
  fields = json.loads((workdir / checkpoints.CONFIG_FILE).read_text())
  fields['model']['aspp'] = True  # the weights were trained without
  (workdir / checkpoints.CONFIG_FILE).write_text(json.dumps(fields))
  step = workdir / checkpoints.BEST_DIR / '1'
  message = (f"{step}: ['params']['goal_decoder']['center']['branch1']['bias'] is missing "
             f'there and (128,) in the model of {workdir}/config.json')
  with pytest.raises(checkpoints.CheckpointError, match=f'^{re.escape(message)}$'):
    checkpoints.load_for_inference(workdir)


def test_another_models_state_in_the_folder_is_one_line(tmp_path):
  with checkpoints.manager(tmp_path / 'checkpoints', max_to_keep=1, async_save=False) as mngr:
    checkpoints.save(mngr, 5, 'state', {'w': jnp.ones((4, 3)), 'b': jnp.ones(3)}, {})
  for target in ({'w': jnp.zeros((5, 3)), 'b': jnp.zeros(3)},  # another shape
                 {'w': jnp.zeros((4, 3)), 'other': jnp.zeros(3)}):  # another tree
    with checkpoints.manager(tmp_path / 'checkpoints', max_to_keep=1) as mngr:
      with pytest.raises(checkpoints.CheckpointError,
                         match=f'^{tmp_path}/checkpoints/5: cannot be restored') as error:
        checkpoints.restore(mngr, 5, 'state', target)
    assert '\n' not in str(error.value)


def test_a_missing_or_damaged_record_shard_is_one_line_naming_the_file(tmp_path, capsys):
  from data_prep import build
  build.build('synthetic', data_dir=tmp_path / 'tfds', size=8, scale=1 / 16,
              show_progress=False)
  shard, = (tmp_path / 'tfds').rglob('synthetic-test.array_record-*')
  argv = ['--baseline', 'cv', '--dataset', 'synthetic', '--data-dir', str(tmp_path / 'tfds'),
          '--split', 'test', '--output', str(tmp_path / 'result')]
  for damage in ('truncated', 'deleted'):
    if damage == 'truncated':
      os.truncate(shard, 100)
    else:
      shard.unlink()
    with pytest.raises(data_source.DamagedRecordsError, match=f'^{shard}: a missing or damaged'):
      data_source.open_split(str(tmp_path / 'tfds'), 'synthetic', 'test')
    capsys.readouterr()
    assert evaluate.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f'error: --data-dir: {shard}: a missing or damaged shard') and (
        err.count('\n') == 1), err


# ------------------------------------------------------------------------- the command lines


def _train_cli(argv: list[str]) -> int:
  """``python -m goalnet_jax.train ARGV``'s exit code, in this process (its own flags)."""
  from absl import flags
  flag_values, argv = flags.FlagValues(), ['train', *argv]
  train.define_flags(flag_values, argv)
  try:
    train.parse_flags(argv, flag_values)
  except SystemExit as e:
    return e.code
  return train.main([], flag_values)


def test_train_says_one_line_and_exits_2(tmp_path, capsys):
  """The issue's table for ``train``: each a line on stderr naming the key or path, code 2,
  before anything is written or JAX's backend starts."""
  a_file = tmp_path / 'a_file'
  a_file.write_text('')
  workdir = ['--workdir', str(tmp_path / 'run')]
  cpu = ['--config', 'configs/jaad_cpu.py']
  cases = [
      (cpu + ['--config.data.scale=-1'],
       'data.scale=-1.0: must be a finite number > 0'),
      (['--config', 'nosuch.py'], 'nosuch.py: no such config file'),
      (cpu + ['--config.trian.lr=1'], 'no such key \'trian\' Did you mean "train"'),
      (cpu + ['--config.train.bach_size=1'], 'no such key \'bach_size\' Did you mean'),
      (cpu + ['--config.train.batch_size=0'], 'train.batch_size=0: must be an integer >= 1'),
      (cpu + ['--config.train.batch_size=abc'], "--config.train.batch_size=abc: invalid literal"),
      (cpu + ['--config.train.learning_rate=-1'],
       'train.learning_rate=-1.0: must be a finite number > 0'),
      (cpu + ['--config.model.norm=foo'], "model.norm='foo': must be one of 'none', 'batch'"),
      (cpu + ['--workdir', str(a_file)], f'--workdir {a_file}: is a file, not a folder'),
  ]
  for argv, message in cases:
    assert _train_cli(workdir + argv) == 2, argv
    err = capsys.readouterr().err
    assert err.startswith('error: ') and err.count('\n') == 1 and message in err, (argv, err)
  assert not (tmp_path / 'run').exists()


def test_the_processes_print_one_line_and_exit_2(model_dir, tmp_path):
  """As a user runs them: absl's ``app.run`` around ``train``, and a restore that fails while
  Orbax's threads still read (their errors must not print)."""
  truncated = tmp_path / 'truncated'
  shutil.copytree(model_dir, truncated)
  for path in _array_files(truncated / checkpoints.BEST_DIR / '1')[:3]:
    os.truncate(path, 10)
  tracks = tmp_path / 'tracks.json'
  tracks.write_text(json.dumps({'image_size': list(helpers.TINY_IMAGE_SIZE), 'tracks': []}))
  commands = {
      'train': ([sys.executable, '-m', 'goalnet_jax.train', '--workdir', str(tmp_path / 'run'),
                 '--config', 'configs/jaad_cpu.py', '--config.trian.lr=1'],
                'error: --config: no such key \'trian\' Did you mean "train" instead of "trian"?'),
      'predict': ([sys.executable, '-m', 'goalnet_jax.predict', '--checkpoint', str(truncated),
                   '--input', str(tracks), '--output', str(tmp_path / 'out.json')],
                  f'error: {truncated / checkpoints.BEST_DIR / "1"}: cannot be restored, damaged'),
  }
  running = {name: subprocess.Popen(argv, cwd=REPO_ROOT, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, (argv, _) in commands.items()}
  for name, process in running.items():
    _, err = process.communicate(timeout=120)
    assert process.returncode == 2, (name, err)
    assert err.count('\n') == 1 and err.startswith(commands[name][1]), (name, err)
