"""The replay ring against a plain statement of its semantics, written here as Python lists.

Two worlds, a ring of 8 slots per world, 19 steps (so the ring wraps twice), episodes that end
by the time limit (world 0, every 3 steps) and by termination (world 1, at steps 4 and 12).
Each frame's pixels encode (world, step), so a stacked observation shows exactly which frames
it holds. The reference: an observation at step ``s`` of an episode that began at ``e0`` is
the frames ``max(s - F + 1 .. s, e0)`` (the episode's first frame repeated, as DrQ does);
view ``v`` of ``V`` is the observation at ``t - V + 1 + v``; a transition is sampled only if
its next frame is stored and in the same episode (or it terminated), and all its frames are
still in the ring.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsc_jax import replay

E, L, A, V, F, STEPS = 2, 8, 2, 2, 2, 19
H = V + F - 2  # history of a stack


def _frame(e, t):
  return np.full((1, 1, 3), [e, t, 7], np.uint8)  # (H, W, 3): world, step, marker


def _episodes():
  """Per world: the list of (step, episode start, ended, terminal) of the simulated run."""
  out = []
  for e in range(E):
    rows, start = [], 0
    for t in range(STEPS):
      end_trunc = e == 0 and (t - start) == 2
      end_term = e == 1 and t in (4, 12)
      rows.append((t, start, end_trunc or end_term, end_term))
      if end_trunc or end_term:
        start = t + 1
    out.append(rows)
  return out


@pytest.fixture(scope="module")
def ring():
  episodes = _episodes()
  add_frame, add_step = jax.jit(replay.add_frame), jax.jit(replay.add_step)
  r = replay.init(E, L, 1, 1, A)
  for t in range(STEPS):
    frames = np.stack([_frame(e, t) for e in range(E)])
    k = np.array([t - episodes[e][t][1] for e in range(E)], np.int32)
    r = add_frame(r, jnp.asarray(frames), jnp.asarray(k))
    action = np.array([[e, t] for e in range(E)], np.float32)
    reward = np.array([10 * e + t for e in range(E)], np.float32)
    term = np.array([episodes[e][t][3] for e in range(E)], np.float32)
    cut = np.array([episodes[e][t][2] and not episodes[e][t][3] for e in range(E)], np.float32)
    r = add_step(r, action, reward, term, cut)
  return r, episodes


def _obs_ref(e, t, start):
  """(V, F) (world, step) pairs of the observation at t in the episode begun at ``start``."""
  return [[(e, max(s - F + 1 + i, start)) for i in range(F)] for s in range(t - V + 1, t + 1)]


def _decode(obs):
  """(V, 1, 1, 3F) uint8 -> (V, F) (world, step) pairs; checks the marker channel."""
  x = np.asarray(obs).reshape(V, F, 3)
  assert np.all(x[..., 2] == 7)
  return [[(int(x[v, i, 0]), int(x[v, i, 1])) for i in range(F)] for v in range(V)]


def _valid_ref(episodes):
  n = STEPS
  valid = set()
  for e in range(E):
    for t, start, ended, terminal in episodes[e]:
      if t > n - 2 or (ended and not terminal):
        continue
      if t - min(H, t - start) < n - L:  # its oldest frame has been overwritten
        continue
      valid.add((e, t))
  return valid


def test_valid_mask(ring):
  r, episodes = ring
  mask, times = jax.tree.map(
    np.asarray, jax.jit(lambda r: (replay.valid(r, H), replay.slot_times(r)))(r)
  )
  got = {(e, int(times[j])) for e in range(E) for j in range(L) if mask[e, j]}
  assert got == _valid_ref(episodes)
  # wrapped: slot j holds the newest step = j mod L
  assert sorted(times.tolist()) == list(range(STEPS - L, STEPS))


def test_samples_match_reference(ring):
  r, episodes = ring
  draw = lambda r, k: replay.sample(r, replay.cdf(replay.valid(r, H)), k, 512, V, F)
  s = jax.tree.map(np.asarray, jax.jit(draw)(r, jax.random.PRNGKey(0)))
  valid = _valid_ref(episodes)
  seen = set()
  for i in range(512):
    e, t = int(s.world[i]), int(s.time[i])
    assert (e, t) in valid
    seen.add((e, t))
    _, start, ended, terminal = episodes[e][t]
    assert _decode(s.obs[i]) == _obs_ref(e, t, start)
    if not terminal:  # the next observation: the same episode one step on
      assert _decode(s.next_obs[i]) == _obs_ref(e, t + 1, start)
    assert s.action[i].tolist() == [e, t]
    assert float(s.reward[i]) == 10 * e + t
    assert float(s.terminal[i]) == float(terminal)
  assert seen == valid  # every valid transition drawn (512 draws of 8 or so)


def test_latest_obs_is_the_acting_stack(ring):
  r, episodes = ring
  obs = np.asarray(jax.jit(lambda r: replay.latest_obs(r, V, F))(r))
  for e in range(E):
    t, start = STEPS - 1, episodes[e][STEPS - 1][1]
    assert _decode(obs[e]) == _obs_ref(e, t, start)


def test_stack_layout_newest_last():
  win = jnp.arange(4, dtype=jnp.uint8).reshape(1, 4, 1, 1, 1) * jnp.ones((1, 1, 1, 1, 3), jnp.uint8)
  x = np.asarray(
    jax.jit(lambda w: replay.stack(w, 2, 3))(win)
  )  # 2 views of 3 frames from a 4-frame window
  assert x.shape == (1, 2, 1, 1, 9)
  assert x[0, 0, 0, 0, ::3].tolist() == [0, 1, 2] and x[0, 1, 0, 0, ::3].tolist() == [1, 2, 3]
