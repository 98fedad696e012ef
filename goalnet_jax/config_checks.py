"""A configuration is checked once, where it is loaded: every key's type and range and the
combinations that cannot work, each failure one line naming the key, its value and what is
allowed.

The rules are written next to the defaults, one line per key (``configs/base.RULES``, with the
combinations in ``configs/base.COMBINATIONS``) out of the kinds of rule in
``goalnet_jax.config_rules``; this module applies them. Every way a config comes in passes
through ``check``: ``train``'s ``--config`` flag (``flag_config``), ``evaluate --config``
(``load_file``: a .py or a JSON config), a checkpoint's ``config.json``
(``checkpoints.load_config``: predict, evaluate, export, visualize, ``init.checkpoint``) and
the benchmarks' configs; ``train`` also checks its batches against the devices
(``check_devices``) once JAX knows them. The code that uses a value trusts it.

A checkpoint's ``config.json`` may lack keys (written before they existed): the keys present
are checked, and a combination only when all of its keys are there. A key no rule knows is an
error (a config of another version, or a new key whose rule is missing).
"""

from __future__ import annotations

import importlib.util
import json
import pathlib
from typing import Any, Callable, Iterator, Mapping

import ml_collections

from goalnet_jax import config_rules


class ConfigError(Exception):
  """A configuration that cannot run; the message is one line naming the key, the value and
  what is allowed."""


def flat(config: Mapping[str, Any] | ml_collections.ConfigDict, prefix: str = ''
         ) -> Iterator[tuple[str, Any]]:
  """(dotted key, value) of every leaf of a nested config; lists and tuples are leaves."""
  for name, value in config.items():
    if isinstance(value, (Mapping, ml_collections.ConfigDict)):
      yield from flat(value, f'{prefix}{name}.')
    else:
      yield f'{prefix}{name}', value


# ------------------------------------------------------------------------------- checking


def _rules() -> tuple[Mapping[str, Any], tuple[config_rules.Combination, ...]]:
  # Imported when first checked: configs/base.py imports the model code for its choices.
  from configs import base
  return base.RULES, base.COMBINATIONS


def problems(config: Mapping[str, Any] | ml_collections.ConfigDict) -> list[str]:
  """Every key of ``config`` that no rule allows, as ``key=value: what is allowed`` lines."""
  rules, combinations = _rules()
  values = dict(flat(config))
  found, bad = [], set()
  for key, value in values.items():
    rule = rules.get(key)
    if rule is None:
      found.append(f'{key}={value!r}: not a key of this version\'s configs (configs/base.py)')
    elif not rule.allows(value):
      found.append(f'{key}={value!r}: must be {rule.allowed()}')
    else:
      continue
    bad.add(key)
  for combination in combinations:
    keys = (combination.key, *combination.others)
    if any(key not in values or key in bad for key in keys):
      continue
    if not combination.test(*(values[key] for key in keys)):
      given = ', '.join(f'{key}={values[key]!r}' for key in combination.others)
      found.append(f'{combination.key}={values[combination.key]!r}: {combination.needs} '
                   f'({given})')
  return found


def check(config: Mapping[str, Any] | ml_collections.ConfigDict, source: str = 'config') -> None:
  """Raises ``ConfigError`` with the first of ``problems``, prefixed by ``source`` (the file or
  flag the config came from)."""
  found = problems(config)
  if found:
    raise ConfigError(f'{source}: {found[0]}')


def check_devices(config: ml_collections.ConfigDict, device_count: int,
                  source: str = 'config') -> None:
  """The global batches split evenly over the ``device_count`` devices (``parallel``)."""
  for key, size in (('train.batch_size', config.train.batch_size),
                    ('train.eval_batch_size', config.train.eval_batch_size)):
    if size % device_count:
      raise ConfigError(f'{source}: {key}={size!r}: must be divisible by the {device_count} '
                        'devices')


def _innermost(error: BaseException) -> BaseException:
  while error.args and isinstance(error.args[0], BaseException):
    error = error.args[0]
  return error


def one_line(error: BaseException) -> str:
  """An exception's message on one line (a KeyError's text, not its repr)."""
  error = _innermost(error)
  text = error.args[0] if isinstance(error, KeyError) and error.args else error
  return ' '.join(str(text).split())


def load_error_line(error: BaseException) -> str:
  """What ml_collections raised loading a config or applying an override, on one line; a key
  the config does not have (a KeyError, in an AttributeError for a leaf) is 'no such key' with
  ml_collections' text: the key and the nearest ("'trian' Did you mean "train" ...")."""
  prefix = 'no such key ' if isinstance(_innermost(error), KeyError) else ''
  return prefix + one_line(error)


def _loaded(get_config: Callable[[], Any], source: str) -> ml_collections.ConfigDict:
  """``get_config()`` checked; what ml_collections raises on a misspelt key or a value of the
  wrong type becomes the same one line."""
  try:
    config = get_config()
  except (KeyError, AttributeError, TypeError, ValueError) as e:
    raise ConfigError(f'{source}: {load_error_line(e)}') from None
  if not isinstance(config, ml_collections.ConfigDict):
    raise ConfigError(f'{source}: get_config() returned {type(config).__name__}, not a '
                      'ConfigDict')
  check(config, source)
  return config


# TTST threshold of a config written before data.ttst_threshold existed: the authors' JAAD and
# PIE setting (configs/base.py), which every dataset of this project used when that field came.
LEGACY_TTST_THRESHOLD = 1e-4


def load_json(path: str | pathlib.Path) -> ml_collections.ConfigDict:
  """A JSON config such as a workdir's ``config.json``, checked; one saved before
  ``data.ttst_threshold`` existed gets ``LEGACY_TTST_THRESHOLD``."""
  try:
    fields = json.loads(pathlib.Path(path).read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ConfigError(f'{path}: not a readable JSON config ({e})') from None
  if not isinstance(fields, dict):
    raise ConfigError(f'{path}: not a JSON object')
  config = ml_collections.ConfigDict(fields)
  if 'data' in config and 'ttst_threshold' not in config.data:
    config.data.ttst_threshold = LEGACY_TTST_THRESHOLD
  check(config, str(path))
  return config


def load_file(path: str | pathlib.Path) -> ml_collections.ConfigDict:
  """A config file, checked: ``get_config()`` of a Python one such as ``configs/jaad.py``, or
  a JSON one such as a workdir's ``config.json`` (``load_json``)."""
  file = pathlib.Path(path)
  if not file.is_file():
    raise ConfigError(f'{file}: no such config file')
  if file.suffix == '.json':
    return load_json(file)
  if file.suffix != '.py':
    raise ConfigError(f'{file}: not a config file (a .py with get_config(), or a .json)')
  spec = importlib.util.spec_from_file_location(f'_config_{file.stem}', file)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, 'get_config'):
    raise ConfigError(f'{file}: has no get_config()')
  return _loaded(module.get_config, str(file))


def flag_config(flag_values, name: str = 'config') -> ml_collections.ConfigDict:
  """The config of an ``ml_collections.config_flags`` flag (its file loaded and the
  ``--config.key=value`` overrides applied on first access), checked."""
  path = flag_values[name].config_filename.split(':', 1)[0]
  if not pathlib.Path(path).is_file():
    raise ConfigError(f'--{name} {path}: no such config file')
  try:
    return _loaded(lambda: flag_values[name].value, f'--{name} {path}')
  except OSError as e:  # ml_collections' wrapper of an error inside the file
    raise ConfigError(f'--{name} {path}: {one_line(e)}') from None
