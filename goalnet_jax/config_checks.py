"""A configuration is checked once, where it is loaded: every key's type and range and the
combinations that cannot work, each failure one line naming the key, its value and what is
allowed.

The rules are written next to the defaults, one line per key (``configs/base.RULES``, with the
combinations in ``configs/base.COMBINATIONS``); this module holds the kinds of rule and applies
them. Every way a config comes in passes through ``check``: ``train``'s ``--config`` flag
(``flag_config``), ``evaluate --config`` (``load_file``), a checkpoint's ``config.json``
(``checkpoints.load_config``: predict, evaluate, export, visualize, ``init.checkpoint``) and
the benchmarks' configs; ``train`` also checks its batches against the devices
(``check_devices``) once JAX knows them. The code that uses a value trusts it.

A checkpoint's ``config.json`` may lack keys (written before they existed): the keys present
are checked, and a combination only when all of its keys are there. A key no rule knows is an
error (a config of another version, or a new key whose rule is missing).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import pathlib
from typing import Any, Callable, Iterator, Mapping

import ml_collections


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


# ---------------------------------------------------------------------------- kinds of rule


def _is_number(value: Any) -> bool:
  # bool is an int to Python, never a number to a config.
  return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class Number:
  """An integer (``integer``) or a finite number from ``low`` to ``high`` (None: unbounded),
  the ends in or out as ``brackets`` say ('(]': low out, high in), or one of
  ``also``: values outside the range that mean something of their own, as (value, meaning)
  pairs (``((-1, 'all'),)``)."""
  integer: bool
  low: float | None = None
  high: float | None = None
  brackets: str = '[]'
  odd: bool = False
  also: tuple[tuple[Any, str], ...] = ()

  def allows(self, value: Any) -> bool:
    if any(value == special and type(value) is type(special) for special, _ in self.also):
      return True
    if not _is_number(value) or not math.isfinite(value):
      return False
    if self.integer and not isinstance(value, int):
      return False
    if self.low is not None and (value < self.low or (self.brackets[0] == '(' and
                                                      value == self.low)):
      return False
    if self.high is not None and (value > self.high or (self.brackets[1] == ')' and
                                                        value == self.high)):
      return False
    return not self.odd or value % 2 == 1

  def allowed(self) -> str:
    kind = 'an odd integer' if self.odd else 'an integer' if self.integer else 'a finite number'
    if self.low is not None and self.high is not None:
      text = f'{kind} in {self.brackets[0]}{self.low:g}, {self.high:g}{self.brackets[1]}'
    elif self.low is not None:
      text = f'{kind} {">" if self.brackets[0] == "(" else ">="} {self.low:g}'
    elif self.high is not None:
      text = f'{kind} {"<" if self.brackets[1] == ")" else "<="} {self.high:g}'
    else:
      text = kind
    return text + ''.join(f', or {special!r} ({meaning})' for special, meaning in self.also)


def integer(low: int | None = None, *, odd: bool = False,
            also: Mapping[Any, str] | None = None) -> Number:
  """An integer >= ``low``, or a key of ``also``: legal values below it, with their meaning
  (``integer(1, also={-1: 'all'})``)."""
  return Number(True, low, odd=odd, also=tuple((also or {}).items()))


def real(low: float | None = None, high: float | None = None, brackets: str = '[]') -> Number:
  """A finite number in ``low``..``high`` (None: unbounded), ends as ``brackets`` say ('(]')."""
  return Number(False, low, high, brackets)


@dataclasses.dataclass(frozen=True)
class OneOf:
  """One of ``choices``."""
  choices: tuple[Any, ...]

  def allows(self, value: Any) -> bool:
    return any(value == choice and type(value) is type(choice) for choice in self.choices)

  def allowed(self) -> str:
    return 'one of ' + ', '.join(repr(choice) for choice in self.choices)


@dataclasses.dataclass(frozen=True)
class Kind:
  """A value of one Python type (``str``, ``bool``), named for the message."""
  python_type: type
  name: str

  def allows(self, value: Any) -> bool:
    return isinstance(value, self.python_type)

  def allowed(self) -> str:
    return self.name


@dataclasses.dataclass(frozen=True)
class ListOf:
  """A list or tuple (of ``length`` entries, None: any), each allowed by ``entry``."""
  entry: Any
  length: int | None = None

  def allows(self, value: Any) -> bool:
    return (isinstance(value, (list, tuple)) and self.length in (None, len(value))
            and all(self.entry.allows(item) for item in value))

  def allowed(self) -> str:
    size = f'{self.length} ' if self.length is not None else ''
    return f'a list of {size}entries, each {self.entry.allowed()}'


@dataclasses.dataclass(frozen=True)
class Combination:
  """``key`` works only together with ``others``: ``test(key's value, *others' values)``;
  ``needs`` says what it needs."""
  key: str
  others: tuple[str, ...]
  test: Callable[..., bool]
  needs: str


FLAG = Kind(bool, 'True or False')
TEXT = Kind(str, 'a string')
COUNT = integer(1)                # sizes, intervals in steps
STEPS = integer(0)                # steps, epochs, seeds, worker counts: 0 legal
POSITIVE = real(0, brackets='(]')  # rates, scales, sigmas
FRACTION = real(0, 1, '[)')       # thresholds, decays, dropout


# ------------------------------------------------------------------------------- checking


def _rules() -> tuple[Mapping[str, Any], tuple[Combination, ...]]:
  # Imported here: configs/base.py builds its table out of this module's rules.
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


def load_file(path: str | pathlib.Path) -> ml_collections.ConfigDict:
  """``get_config()`` of a config file such as ``configs/jaad.py``, checked."""
  file = pathlib.Path(path)
  if not file.is_file():
    raise ConfigError(f'{file}: no such config file')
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
