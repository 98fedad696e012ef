"""The kinds of rule that ``configs/base.RULES`` writes next to each default (a number in a
range, one of a tuple, a flag, a list of ...) and the ``Combination`` of ``COMBINATIONS``;
``goalnet_jax.config_checks`` applies them. This module imports no config, so that the config
files can build their tables out of it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping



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
