"""Config fields that document and check themselves.

A frozen config dataclass declares each field with :func:`field`: its default, what it means,
its unit and its valid values travel as the field's metadata. From that one declaration
:func:`check` validates an instance (types, finite numbers, ranges, choices; one-line
:class:`ConfigError` messages), :func:`describe` writes the field's ``--help`` line and
:func:`parse` reads a value from command-line text. Any such dataclass works
(``mfsc_jax.config.TrainConfig``; ``experiments/common.py`` builds the flags). No jax here.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from typing import Any, Dict, Optional, Sequence, Tuple

_NUMBER = (int, float)


class ConfigError(ValueError):
  """A user-facing configuration error (printed without traceback by the CLI)."""


def field(
  default: Any,
  doc: str,
  *,
  unit: str = "",
  ge: Optional[float] = None,
  gt: Optional[float] = None,
  le: Optional[float] = None,
  lt: Optional[float] = None,
  choices: Optional[Sequence[Any]] = None,
  none: str = "",
  aliases: Optional[Dict[str, Any]] = None,
) -> Any:
  """A dataclass field with its documentation and valid values.

  Args:
    default: the default value (immutable: numbers, strings, tuples, None).
    doc: what the field means, one phrase (the ``--help`` text).
    unit: the unit of a number ("env steps per seed", "px"); "" for none.
    ge, gt, le, lt: bounds of a number (>=, >, <=, <).
    choices: the valid values (strings).
    none: for an Optional field, what None means ("all views of the env").
    aliases: command-line words standing for values ({"all": 0}).
  """
  meta = {
    "doc": doc,
    "unit": unit,
    "ge": ge,
    "gt": gt,
    "le": le,
    "lt": lt,
    "choices": None if choices is None else tuple(choices),
    "none": none,
    "aliases": dict(aliases or {}),
  }
  return dataclasses.field(default=default, metadata=meta)


@functools.lru_cache(maxsize=None)
def _hints(cls) -> Dict[str, Any]:
  return typing.get_type_hints(cls)


def kind(cls, f: dataclasses.Field) -> Tuple[type, bool]:
  """``(base type, optional)`` of a field: base one of bool, int, float, str, tuple."""
  t = _hints(cls)[f.name]
  optional = False
  if typing.get_origin(t) is typing.Union:
    args = [a for a in typing.get_args(t) if a is not type(None)]
    optional, t = len(args) < len(typing.get_args(t)), args[0]
  base = typing.get_origin(t) or t
  return base, optional


def type_name(cls, f: dataclasses.Field) -> str:
  base, optional = kind(cls, f)
  name = {tuple: "LIST"}.get(base, getattr(base, "__name__", str(base)).upper())
  return name


def _bounds(meta) -> str:
  lo = meta.get("ge"), "["
  if meta.get("gt") is not None:
    lo = meta["gt"], "("
  hi = meta.get("le"), "]"
  if meta.get("lt") is not None:
    hi = meta["lt"], ")"
  if lo[0] is not None and hi[0] is not None:
    return f"in {lo[1]}{_num(lo[0])}, {_num(hi[0])}{hi[1]}"
  if lo[0] is not None:
    return f"{'>=' if lo[1] == '[' else '>'} {_num(lo[0])}"
  if hi[0] is not None:
    return f"{'<=' if hi[1] == ']' else '<'} {_num(hi[0])}"
  return ""


def _num(x) -> str:
  return str(int(x)) if isinstance(x, float) and x.is_integer() else str(x)


def format_value(v: Any) -> str:
  """A config value as typed on the command line (tuples as comma lists)."""
  if v is None:
    return "none"
  if isinstance(v, bool):
    return str(v).lower()
  if isinstance(v, (tuple, list)):
    return ",".join(str(x) for x in v)
  return str(v)


def describe(cls, f: dataclasses.Field, default: Any = dataclasses.MISSING) -> str:
  """One help line: the field's meaning, unit, valid values and default (``default`` given, or
  the dataclass's)."""
  meta = f.metadata
  parts = []
  if meta.get("unit"):
    parts.append(meta["unit"])
  if meta.get("choices"):
    parts.append("one of " + ", ".join(str(c) for c in meta["choices"]))
  b = _bounds(meta)
  if b:
    parts.append(b)
  if meta.get("none"):
    parts.append(f"none = {meta['none']}")
  for word, value in (meta.get("aliases") or {}).items():
    parts.append(f"{word} = {format_value(value)}")
  default = f.default if default is dataclasses.MISSING else default
  parts.append(f"default {format_value(default)}")
  doc = meta.get("doc") or f"config field {f.name}"
  return f"{doc} ({'; '.join(parts)})"


def parse(cls, f: dataclasses.Field, text: str) -> Any:
  """The value of ``f`` that command-line ``text`` stands for; ConfigError if none."""
  base, optional = kind(cls, f)
  low = text.strip().lower()
  aliases = {k.lower(): v for k, v in (f.metadata.get("aliases") or {}).items()}
  if low in aliases:
    return aliases[low]
  if optional and low in ("none", "null", ""):
    return None
  try:
    if base is bool:
      if low in ("1", "true", "yes", "on"):
        return True
      if low in ("0", "false", "no", "off"):
        return False
      raise ValueError
    if base is int:
      v = float(text)
      if not math.isfinite(v) or v != int(v):
        raise ValueError
      return int(v)
    if base is float:
      return float(text)
    if base is tuple:
      return tuple(s.strip() for s in text.split(",") if s.strip())
    return text
  except ValueError:
    raise ConfigError(
      f"bad value {text!r} for {f.name} (expected {type_name(cls, f).lower()}"
      f"{' or none' if optional else ''})"
    ) from None


def check(cfg) -> None:
  """Raises ConfigError (one line) for the first field of ``cfg`` whose value is of the wrong
  type, not finite, out of its range or not one of its choices."""
  cls = type(cfg)
  for f in dataclasses.fields(cfg):
    check_value(cls, f, getattr(cfg, f.name))


def check_value(cls, f: dataclasses.Field, v: Any) -> None:
  base, optional = kind(cls, f)
  name, meta = f.name, f.metadata

  def err(msg):
    raise ConfigError(msg)

  if v is None:
    if not optional:
      err(f"{name} must be set (got none)")
    return
  if base is bool:
    if not isinstance(v, bool):
      err(f"{name} must be true or false (got {v!r})")
    return
  if base in _NUMBER:
    if (
      isinstance(v, bool) or not isinstance(v, _NUMBER) or (base is int and not isinstance(v, int))
    ):
      err(f"{name} must be {'an integer' if base is int else 'a number'} (got {v!r})")
    if not math.isfinite(v):
      err(f"{name} must be a finite number (got {v})")
    ok = (
      (meta.get("ge") is None or v >= meta["ge"])
      and (meta.get("gt") is None or v > meta["gt"])
      and (meta.get("le") is None or v <= meta["le"])
      and (meta.get("lt") is None or v < meta["lt"])
    )
    if not ok:
      err(f"{name} must be {_bounds(meta)} (got {v})")
  elif base is str and not isinstance(v, str):
    err(f"{name} must be a string (got {v!r})")
  elif base is tuple and not (isinstance(v, tuple) and all(isinstance(x, str) for x in v)):
    err(f"{name} must be a list of names (got {v!r})")
  choices = meta.get("choices")
  if choices and v not in choices:
    err(f"unknown {name} {v!r}; valid: {', '.join(str(c) for c in choices)}")
