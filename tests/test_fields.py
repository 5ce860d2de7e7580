"""mfsc_jax.fields on a config dataclass of its own (the machinery is for any frozen config, not
only TrainConfig), and the one-line errors of the plot and eval_sweep commands."""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from typing import Optional, Tuple

import pytest

from experiments import common, eval_sweep, plot
from mfsc_jax import fields
from mfsc_jax.fields import ConfigError, field

GOLDEN_RUN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden", "toy_run")


@dataclasses.dataclass(frozen=True)
class Demo:
  rate: float = field(0.1, "step size", unit="1/s", gt=0)
  count: int = field(2, "how many", ge=1, le=5)
  mode: str = field("a", "which one", choices=("a", "b"))
  limit: Optional[int] = field(None, "cap", ge=1, none="no cap")
  names: Optional[Tuple[str, ...]] = field(None, "names", none="all")
  flag: bool = field(False, "switch")
  workers: int = field(1, "workers", ge=0, aliases={"all": 0})


@pytest.mark.parametrize(
  "change, message",
  [
    (dict(rate=math.nan), "rate must be a finite number (got nan)"),
    (dict(rate=math.inf), "rate must be a finite number (got inf)"),
    (dict(rate=0.0), "rate must be > 0 (got 0.0)"),
    (dict(count=6), "count must be in [1, 5] (got 6)"),
    (dict(count=0), "count must be in [1, 5] (got 0)"),
    (dict(count=2.5), "count must be an integer (got 2.5)"),
    (dict(count=True), "count must be an integer (got True)"),
    (dict(mode="c"), "unknown mode 'c'; valid: a, b"),
    (dict(limit=0), "limit must be >= 1 (got 0)"),
    (dict(flag=1), "flag must be true or false (got 1)"),
    (dict(names=("x", 1)), "names must be a list of names (got ('x', 1))"),
    (dict(workers=-1), "workers must be >= 0 (got -1)"),
  ],
)
def test_check_names_the_field_and_the_rule(change, message):
  fields.check(Demo())  # the defaults pass
  fields.check(Demo(limit=3, names=("x",), count=5, workers=0))
  with pytest.raises(ConfigError) as e:
    fields.check(dataclasses.replace(Demo(), **change))
  assert str(e.value) == message


def test_parse_describe_and_flags_of_any_config_dataclass(capsys):
  f = {x.name: x for x in dataclasses.fields(Demo)}
  assert fields.parse(Demo, f["limit"], "none") is None
  assert fields.parse(Demo, f["names"], "a, b") == ("a", "b")
  assert fields.parse(Demo, f["count"], "4") == 4 and fields.parse(Demo, f["flag"], "on") is True
  assert fields.parse(Demo, f["workers"], "ALL") == 0
  with pytest.raises(ConfigError, match=r"bad value 'x' for count \(expected int\)"):
    fields.parse(Demo, f["count"], "x")
  with pytest.raises(ConfigError, match="expected int or none"):
    fields.parse(Demo, f["limit"], "1.5")
  assert fields.describe(Demo, f["rate"]) == "step size (1/s; > 0; default 0.1)"
  assert fields.describe(Demo, f["limit"], 4) == "cap (>= 1; none = no cap; default 4)"
  assert fields.describe(Demo, f["mode"]) == "which one (one of a, b; default a)"

  p = common.Parser(prog="demo")
  common.add_config_flags(p, Demo, {"count": 3}, presets={"big": {"count": 5}})
  args = p.parse_args(["--rate", "0.5", "--limit", "none", "--workers", "all"])
  assert common.config_flags(args, Demo) == {"rate": 0.5, "limit": None, "workers": 0}
  assert common.parse_set(["mode=b"], Demo) == {"mode": "b"}
  help_text = " ".join(p.format_help().split())
  assert "--count INT how many (in [1, 5]; default 3; --preset big 5)" in help_text
  with pytest.raises(SystemExit) as e:
    p.parse_args(["--rate"])
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert err.strip() == "demo: error: argument --rate: expected one argument (--help for usage)"


def test_plot_and_eval_sweep_errors_are_one_line(tmp_path, capsys):
  empty = tmp_path / "empty"
  empty.mkdir()
  assert plot.main(["bars", str(empty), "--out", str(tmp_path / "fig")]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("plot: error: no eval CSVs in") and len(err.splitlines()) == 1, err
  assert plot.main(["bars", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "f")]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("plot: error:") and len(err.splitlines()) == 1, err
  run = tmp_path / "run"
  shutil.copytree(GOLDEN_RUN, run)
  assert eval_sweep.main([str(run), "--step", "5"]) == 2
  err = capsys.readouterr().err.strip()
  assert err == f"eval_sweep: error: {run}: no checkpoint at step 5 (steps: 1)", err
  with pytest.raises(SystemExit) as e:
    eval_sweep.main([str(run), "--episodes", "many"])
  assert e.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
