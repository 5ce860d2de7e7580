"""mfsc_jax.evaluate, envs.noisy_view, experiments.eval_sweep (CPU, toy/reach, tiny configs)."""

from __future__ import annotations

import csv
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import envs
from envs.noisy_view import NOISE_VIEW, NoiseStream, NoisyView
from experiments import eval_sweep, plot, ppo_metaworld
from mfsc_jax import agent as agent_lib
from mfsc_jax import analysis, networks, ppo, run_io
from mfsc_jax import checkpoint as ckpt_lib
from mfsc_jax import config as config_lib
from mfsc_jax import evaluate as ev
from tests.conftest import TINY_TOY_RUN

# A very small MFSC agent on toy/reach (16 px renders, no crop).
TINY = config_lib.preset(
  "tiny",
  image_size=16,
  crop_size=16,
  mask_grid=4,
  cnn_channels=4,
  cnn_layers=1,
  latent_dim=16,
  fusion_heads=2,
  episode_length=6,
)


def _init_params(cfg, env, num_seeds, key=0):
  agent = agent_lib.make_agent(cfg, env.action_size)
  spec = env.observation_spec()
  v, c = spec["pixels"][0][1], spec["pixels"][0][-1]

  def init(k):
    pix, _ = agent_lib.network_input(
      cfg, jnp.zeros((1, v, env.image_size, env.image_size, c), jnp.uint8)
    )
    return agent.init(
      k, pix, jnp.zeros((1, spec["proprio"][0][-1])), jnp.zeros((1, env.action_size))
    )

  return jax.jit(jax.vmap(init))(jax.random.split(jax.random.PRNGKey(key), num_seeds))


# --------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("n", [2, 3, 4, 7, 12])
@pytest.mark.parametrize("confidence", [0.9, 0.95])
def test_t_interval_matches_scipy(n, confidence):
  x = np.random.default_rng(n).normal(3.0, 2.0, n)
  mean, lo, hi = analysis.t_interval(x, confidence)
  ref = stats.t.interval(confidence, n - 1, loc=x.mean(), scale=stats.sem(x))
  np.testing.assert_allclose([lo, hi], ref, rtol=1e-10)
  assert mean == pytest.approx(x.mean())


def test_t_interval_degenerate():
  assert np.isnan(analysis.t_interval([1.0])[1]) and analysis.t_interval([1.0])[0] == 1.0
  assert np.isnan(analysis.t_interval([])[0])
  m, lo, hi = analysis.t_interval([1.0, np.nan, 3.0])  # NaNs dropped
  np.testing.assert_allclose([lo, hi], stats.t.interval(0.95, 1, loc=2.0, scale=stats.sem([1, 3])))


# --------------------------------------------------------------------------- conditions


def test_expand_conditions():
  views = ("view1", "view2", "view3")
  assert ev.expand_conditions("all", views) == (
    "full",
    "missing:view1",
    "missing:view2",
    "missing:view3",
    "missing:random",
  )
  noisy = views + (NOISE_VIEW,)
  assert ev.expand_conditions("all", noisy, noisy_agent=True) == (
    "noisy",
    "missing:view1",
    "missing:view2",
    "missing:view3",
    "missing:random",
  )
  assert ev.expand_conditions("full,missing:view2,full", views) == ("full", "missing:view2")
  with pytest.raises(ValueError, match="noisy"):
    ev.expand_conditions("noisy", views)
  with pytest.raises(ValueError, match="view9"):
    ev.expand_conditions("missing:view9", views)
  with pytest.raises(ValueError, match="unknown condition"):
    ev.expand_conditions("bogus", views)
  static, rand, pool = ev.condition_masks(("full", "missing:view2", "missing:random"), noisy)
  np.testing.assert_array_equal(static, [[1, 1, 1, 1], [1, 0, 1, 1], [1, 1, 1, 1]])
  np.testing.assert_array_equal(rand, [0, 0, 1])
  np.testing.assert_array_equal(pool, [1, 1, 1, 0])  # the noise view is never the random miss


# --------------------------------------------------------------------------- mask token


def test_missing_view_is_the_mask_token():
  env = envs.make("toy/reach", num_envs=4, image_size=16)
  params = jax.tree.map(lambda x: x[0], _init_params(TINY, env, 1))
  agent = agent_lib.make_agent(TINY, env.action_size)
  state = jax.jit(env.reset)(jax.random.PRNGKey(1))
  pix, prop = state.obs["pixels"], state.obs["proprio"]
  mask = jnp.array([[True, False, True]] * 4)
  encode = jax.jit(lambda p, m: agent_lib.policy_outputs(agent, TINY, params, p, prop, m)[3])
  out = encode(pix, mask)
  enc = networks.MFSCEncoder(agent_lib.encoder_config(TINY))
  ref = enc.apply({"params": params["params"]["encoder"]}, pix, mask, prop)
  np.testing.assert_allclose(out.fused, ref.fused, atol=1e-6)
  # the substituted embedding is the learnt mask token (checked at the fusion input)
  emb = networks.ViewEncoder(agent_lib.encoder_config(TINY).view).apply(
    {"params": params["params"]["encoder"]["view_encoder"]}, networks.scale_pixels(pix)
  )
  token = params["params"]["encoder"]["fusion"]["mask_token"]
  fusion = networks.FusionTransformer(agent_lib.encoder_config(TINY).transformer)
  fp = {"params": params["params"]["encoder"]["fusion"]}
  by_token = fusion.apply(fp, emb.at[:, 1].set(token))[0]
  np.testing.assert_allclose(fusion.apply(fp, emb, mask)[0], by_token, atol=1e-6)
  # ... so the missing view's pixels do not matter, and the present ones do
  scrambled = pix.at[:, 1].set(255 - pix[:, 1])
  out2 = encode(scrambled, mask)
  np.testing.assert_allclose(out2.fused, out.fused, atol=1e-6)
  out3 = encode(scrambled, jnp.ones_like(mask))
  assert np.abs(np.asarray(out3.fused - out.fused)).max() > 1e-4


def test_baseline_missing_view_is_zeros():
  cfg = TINY.replace(algo="ppo")
  pix = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, 3, 16, 16, 3)), jnp.uint8)
  x, m = agent_lib.network_input(cfg, pix, jnp.array([[True, False, True]] * 2))
  assert m is None and x.shape == (2, 1, 16, 16, 9)
  np.testing.assert_array_equal(x[..., 3:6], 0.0)
  np.testing.assert_allclose(x[:, 0, ..., :3], networks.scale_pixels(pix[:, 0]))


class _ScrambleView:
  """toy/reach with view ``index`` of worlds >= ``first_world`` replaced by state-dependent junk."""

  def __init__(self, env, index, first_world=0):
    self.env, self.index, self.first = env, index, first_world
    for k in (
      "num_envs",
      "action_size",
      "image_size",
      "frame_stack",
      "episode_length",
      "views",
      "reset_accepts_world_keys",
      "renderer",
      "has_success",
    ):
      setattr(self, k, getattr(env, k))

  def observation_spec(self):
    return self.env.observation_spec()

  def _scramble(self, s):
    p = s.obs["pixels"]
    junk = (
      p[:, self.index].astype(jnp.int32) * 37
      + 101
      + (s.data["pos"][:, 0, None, None, None] * 900).astype(jnp.int32)
    ) % 256
    on = (jnp.arange(p.shape[0]) >= self.first)[:, None, None, None]
    view = jnp.where(on, junk.astype(jnp.uint8), p[:, self.index])
    return s.replace(obs={**s.obs, "pixels": p.at[:, self.index].set(view)})

  def reset(self, key):
    return self._scramble(self.env.reset(key))

  def step(self, s, a):
    return self._scramble(self.env.step(s, a))


def test_evaluated_missing_view_ignores_its_pixels():
  """End to end through the evaluator, one program: rows 2-3 see view2 scrambled, rows 0-1
  clean. Scrambling changes "full" but not "missing:view2" (worlds of every row start from the
  same states: paired evaluation; deterministic policy)."""
  conds = ("full", "missing:view2", "full", "missing:view2")
  S, N = 1, 2
  base = envs.make("toy/reach", num_envs=4 * S * N, image_size=16, episode_length=6)
  params = _init_params(TINY, base, S)
  env = _ScrambleView(base, 1, first_world=2 * S * N)
  run = ev.make_evaluator(TINY, env, conds, S, N)
  r = jax.tree.map(np.asarray, run(params, jax.random.PRNGKey(3)))["returns"]
  np.testing.assert_allclose(r[1], r[3], rtol=1e-6)  # missing: pixels do not matter
  assert np.abs(r[0] - r[2]).max() > 1e-6  # present: they do
  assert np.abs(r[0] - r[1]).max() > 1e-6


# --------------------------------------------------------------------------- sweep shapes


def test_sweep_shapes_and_rounds():
  S, E, N = 2, 3, 2  # 3 episodes, 2 side by side -> 2 rounds
  conds = ev.expand_conditions("all", ("view1", "view2", "view3"))
  env = envs.make("toy/reach", num_envs=len(conds) * 2 * S * N, image_size=16, episode_length=6)
  params = _init_params(TINY, env, S)
  r = ev.evaluate(params, TINY, env, "all", None, E, N, "both")
  assert r.conditions == conds * 2 and r.modes == ("deterministic",) * 5 + ("stochastic",) * 5
  assert r.seeds == (0, 1)
  for a in (r.success, r.returns, r.lengths):
    assert a.shape == (10, S, E) and not np.isnan(a).any()
  np.testing.assert_array_equal(r.lengths, 6)
  assert set(np.unique(r.success)) <= {0.0, 1.0}
  assert (r.returns < 0).all()  # toy reward is -distance
  # rounds: episodes of one world slot differ (later rounds start from new states)
  assert not np.allclose(r.returns[0, :, 0], r.returns[0, :, 2])
  rows = r.summary()
  assert len(rows) == 3 * 10
  row = next(
    x
    for x in rows
    if x["condition"] == "full" and x["mode"] == "deterministic" and x["metric"] == "episode_return"
  )
  np.testing.assert_allclose(row["per_seed"], r.returns[0].mean(-1), rtol=1e-6)
  with pytest.raises(ValueError, match="worlds"):
    ev.evaluate(params, TINY, env, "full", None, E, N)
  with pytest.raises(ValueError, match="seeds"):
    ev.evaluate(params, TINY, env, "all", (0, 5), E, N, "both")


# --------------------------------------------------------------------------- noisy view


def test_noisy_view_independent_of_env_state():
  a = NoisyView(envs.make("toy/reach", num_envs=3, image_size=16, episode_length=5))
  assert a.views == ("view1", "view2", "view3", NOISE_VIEW)
  assert a.observation_spec()["pixels"][0] == (3, 4, 16, 16, 3)
  key = jax.random.PRNGKey(0)
  sa = sb = jax.jit(a.reset)(key)
  step_a = step_b = jax.jit(a.step)  # pure: two trajectories of one env object
  noise, task_diff = [], 0.0
  for _ in range(7):
    np.testing.assert_array_equal(sa.obs["pixels"][:, 3], sb.obs["pixels"][:, 3])
    noise.append(np.asarray(sa.obs["pixels"][:, 3]))
    task_diff += float(
      jnp.abs(sa.obs["pixels"][:, :3].astype(float) - sb.obs["pixels"][:, :3].astype(float)).sum()
    )
    sa = step_a(sa, jnp.ones((3, 4)))
    sb = step_b(sb, -jnp.ones((3, 4)))
  assert task_diff > 0  # the envs did differ
  assert all(np.abs(noise[t].astype(int) - noise[t + 1]).sum() > 0 for t in range(6))
  assert not np.array_equal(noise[0][0], noise[0][1])  # worlds get different streams
  # bookkeeping: episode 0 steps 0..4, then episode 1 (auto-reset at step 5)
  np.testing.assert_array_equal(sa.info["noise_episode"], 1)
  np.testing.assert_array_equal(sa.info["noise_step"], 2)
  # the stream is a pure function of (seed, episode, step)
  stream = NoiseStream(16)
  np.testing.assert_array_equal(
    stream.frames(sa.info["noise_seed"], sa.info["noise_episode"], sa.info["noise_step"]),
    sa.obs["pixels"][:, 3],
  )
  assert "noise_seed" not in a._inner(sa).info and a._inner(sa).obs["pixels"].shape[1] == 3


def test_noisy_view_frame_stack():
  env = NoisyView(
    envs.make("toy/reach", num_envs=2, image_size=16, frame_stack=2, episode_length=5)
  )
  s = jax.jit(env.reset)(jax.random.PRNGKey(0))
  p0 = s.obs["pixels"][:, 3]
  np.testing.assert_array_equal(p0[..., :3], p0[..., 3:])  # first frame repeated
  s1 = jax.jit(env.step)(s, jnp.zeros((2, 4)))
  np.testing.assert_array_equal(s1.obs["pixels"][:, 3, ..., :3], p0[..., 3:])  # newest last


# --------------------------------------------------------------------------- grad-cam


def test_grad_cam_shapes():
  env = envs.make("toy/reach", num_envs=2, image_size=16)
  params = jax.tree.map(lambda x: x[0], _init_params(TINY, env, 1))
  s = jax.jit(env.reset)(jax.random.PRNGKey(0))
  cams, attn, feat = jax.jit(lambda p, x, q: analysis.grad_cam(p, TINY, x, q, "action:0"))(
    params, s.obs["pixels"], s.obs["proprio"]
  )
  assert cams.shape == (2, 3, 7, 7) and feat.shape == (2, 3, 7, 7, 4)
  assert float(cams.min()) >= 0 and float(cams.max()) <= 1 + 1e-6
  np.testing.assert_allclose(attn.sum(-1), 1.0, atol=1e-5)
  with pytest.raises(ValueError):
    analysis.grad_cam(params, TINY.replace(algo="ppo"), s.obs["pixels"], s.obs["proprio"])


# --------------------------------------------------------------------------- end to end


# trained_run: tests/conftest.py (shared with ops/tests/test_gpu_campaign.py)


def test_load_run_params_match_checkpoint(trained_run):
  config, params, info = run_io.load_run(trained_run)
  assert info["step"] == 1 and info["env_views"] == ("view1", "view2", "view3")
  # reference: the whole train state restored into make_train's template
  with open(os.path.join(trained_run, "config.json")) as f:
    opts = json.load(f)["env_options"]
  trainer = ppo.make_train(config, envs.make(config.env, **opts))
  ck = ckpt_lib.Checkpointer(os.path.join(trained_run, "checkpoints"))
  state, _ = ck.restore(jax.eval_shape(trainer.init, jax.random.PRNGKey(0)))
  ck.close()
  jax.tree.map(np.testing.assert_array_equal, params, state.params)


def test_eval_sweep_end_to_end(trained_run, tmp_path):
  out = tmp_path / "out"
  assert (
    eval_sweep.main(
      [trained_run, "--episodes", "2", "--conditions", "all", "--modes", "both", "--out", str(out)]
    )
    == 0
  )
  rows = eval_sweep.read_csv(str(out / "eval_e2e.csv"))
  assert len(rows) == 5 * 2 * 3  # conditions x modes x metrics
  conds = {r["condition"] for r in rows}
  assert conds == {"full", "missing:view1", "missing:view2", "missing:view3", "missing:random"}
  for r in rows:
    assert len(r["per_seed"]) == 2 and r["n_seeds"] == "2" and r["episodes"] == "2"
    assert r["algo"] == "mfsc" and r["checkpoint_step"] == "1"
  assert (out / "eval_sweep.csv").exists() and (out / "eval_sweep.md").read_text().count("|") > 50
  # default output: next to the run
  assert eval_sweep.main([trained_run, "--episodes", "1", "--conditions", "full"]) == 0
  with open(os.path.join(trained_run, "eval.csv")) as f:
    assert len(list(csv.DictReader(f))) == 3
  assert eval_sweep.main([str(tmp_path), "--episodes", "1"]) == 2  # not a run dir


def test_action_dependence_separates_open_loop_from_closed_loop(trained_run):
  """The trained policy's mean varies over the observations it visits (spread > 0). With the
  actor's kernel zeroed it acts open-loop: spread exactly 0 and bias = the actor's bias."""
  config, params, _ = run_io.load_run(trained_run)
  p = jax.tree.map(lambda x: x[0], params)
  env = run_io.make_eval_env(config, 2)
  pix, prop = analysis.collect_observations(
    p, config, env, 4, jax.random.PRNGKey(0), deterministic=False
  )
  pix, prop = pix.reshape((-1,) + pix.shape[2:]), prop.reshape((-1,) + prop.shape[2:])
  bias, spread = analysis.action_dependence(p, config, pix, prop)
  assert bias.shape == spread.shape == (env.action_size,)
  assert np.all(spread > 1e-7), spread
  actor = p["params"]["actor_critic"]["actor"]
  b = np.linspace(-0.3, 0.4, env.action_size).astype(np.float32)
  open_loop = jax.tree.map(lambda x: x, p)
  open_loop["params"]["actor_critic"]["actor"] = {
    "kernel": jnp.zeros_like(actor["kernel"]),
    "bias": jnp.asarray(b),
  }
  bias0, spread0 = analysis.action_dependence(open_loop, config, pix, prop)
  np.testing.assert_array_equal(spread0, 0.0)
  np.testing.assert_allclose(bias0, b, rtol=1e-6)


def test_interpret_run_pngs(trained_run, tmp_path):
  paths = plot.interpret_run(trained_run, str(tmp_path), steps=4, num_envs=2, samples=2)
  assert [os.path.basename(p) for p in paths] == [
    "attention_e2e.png",
    "gradcam_e2e.png",
    "policy_e2e.png",
  ]
  for p in paths:
    assert os.path.getsize(p) > 1000


def test_cli_noisy_view_trains_with_a_4th_view(tmp_path):
  """``--noisy-view`` (flag alone) trains one iteration on V+1 views; config.json records it."""
  argv = [
    "--env",
    "toy/reach",
    "--preset",
    "tiny",
    "--noisy-view",
    "--runs-dir",
    str(tmp_path),
    "--name",
    "noisy",
    "--no-progress",
    *TINY_TOY_RUN,
  ]
  assert ppo_metaworld.main(argv) == 0
  run = os.path.join(str(tmp_path), "noisy")
  with open(os.path.join(run, "config.json")) as f:
    meta = json.load(f)
  assert meta["config"]["noisy_view"] is True
  assert meta["env_views"] == ["view1", "view2", "view3", NOISE_VIEW]
  assert "noisy_view" not in meta["env_options"]  # a wrapper, not an envs.make option
  assert run_io.run_uses_noisy_view(meta)
  with open(os.path.join(run, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 1 and np.isfinite(float(rows[0]["loss"]))
  # the trained network saw V+1 = 4 views: positional embedding of [state] + 4 views
  config, params, info = run_io.load_run(run)
  assert config.noisy_view and info["noisy_view"]
  assert info["env_views"] == ("view1", "view2", "view3", NOISE_VIEW)
  assert params["params"]["encoder"]["fusion"]["pos_embedding"].shape[-2] == 4 + 1
