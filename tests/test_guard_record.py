"""tests.golden.guard --record-only: re-records named fixtures alone, and only under the
versions (and CPU, where recorded) the others were recorded under."""

import os

from tests.golden import guard


def _fixture_times():
  return {f: os.stat(os.path.join(guard.HERE, f)).st_mtime_ns for f in os.listdir(guard.HERE)}


def test_record_only_refuses_other_versions_and_unknown_fixtures(monkeypatch, capsys):
  before = _fixture_times()
  monkeypatch.setattr(guard, "versions", lambda: {"jax": "2"})
  monkeypatch.setattr(guard, "cpu", lambda: "this cpu")
  monkeypatch.setattr(guard, "recorded_versions", lambda: {"jax": "1"})
  assert guard.main(["--record-only", "toy_ppo"]) == 2
  assert "record them all" in capsys.readouterr().out
  monkeypatch.setattr(guard, "recorded_versions", lambda: {"jax": "2", "cpu": "another cpu"})
  assert guard.main(["--record-only", "toy_ppo"]) == 2
  assert "record them all" in capsys.readouterr().out
  monkeypatch.setattr(guard, "recorded_versions", lambda: {"jax": "2", "cpu": "this cpu"})
  assert guard.main(["--record-only", "no_such_case"]) == 2
  assert "unknown fixtures ['no_such_case']" in capsys.readouterr().out
  assert guard.main(["--record-only"]) == 2  # no names: the usage
  assert _fixture_times() == before  # nothing was written
