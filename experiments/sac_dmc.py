"""MFSC-SAC and DrQ-style SAC on the DeepMind Control Suite from pixels (one camera).

  python -m experiments.sac_dmc --task cheetah-run --algo mfsc --seeds 4
  python -m experiments.sac_dmc --task cheetah-run --algo sac --seeds 4      # the baseline
  python -m experiments.sac_dmc --env toy/reach --preset tiny --algo mfsc    # CPU demo
  python -m experiments.sac_dmc --resume runs/<name>
  python -m experiments.plot curves runs/<name> runs/<other> --out figures/

Steps: an agent step is one env.step (one decision); a dmc env repeats the action inside it
for action_repeat simulator (control) steps. The budgets --total-sim-steps (default 1M) and
--random-sim-steps count simulator steps per seed, the unit of the paper's / DrQ's DMC "1M
steps": 1M is 125k agent steps on cartpole (repeat 8), 250k on cheetah / reacher / ball_in_cup
(4) and 500k on finger / walker (2). The logged env_steps count agent steps per seed, sim_steps
(= env_steps x action_repeat) simulator steps. Every config field of
mfsc_jax.sac_config.SACConfig has a flag (--updates-per-step 8) and --set field=value; the
update-to-data ratio (updates per transition, per seed) is printed and logged (utd).

Run directory runs/<name>/ as experiments.ppo_metaworld's: config.json, metrics.csv (one row
per chunk and seed), tb/, checkpoints/ (the whole train state, replay ring included: every
checkpoint_every chunks, at the end, and on a signal). --resume continues from the newest
intact checkpoint (--resume-step N: that one) with the saved config (only total_sim_steps,
checkpoint_every, keep_checkpoints may change). Signals: experiments/interrupts.py (the first
stops after the running chunk and saves, exit 130; a second quits at once).
"""

from __future__ import annotations

import sys

from experiments import interrupts

if __name__ == "__main__":  # before jax is imported: a signal during start-up is handled too
  interrupts.install()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from typing import Any, Dict, Optional, Sequence, Tuple  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import envs  # noqa: E402
from experiments import common  # noqa: E402
from mfsc_jax import checkpoint as ckpt_lib  # noqa: E402
from mfsc_jax import sac_config  # noqa: E402
from mfsc_jax.config import ConfigError  # noqa: E402
from mfsc_jax.sac_config import SACConfig  # noqa: E402

PROG = "python -m experiments.sac_dmc"
EXPERIMENT = common.Experiment(
  prog=PROG,
  env_prefix="dmc/",
  default_task="cheetah-run",
  default_preset="paper",
  description=__doc__,
  task_family="dmc",
)


def _preset(name: str) -> Dict[str, Any]:
  return {**sac_config.PRESETS[name]}


def build_parser() -> argparse.ArgumentParser:
  p = common.Parser(
    prog=PROG,
    usage="%(prog)s [--task TASK | --env ENV] [--algo ALGO] [--preset PRESET] [options]\n"
    "       [--<config-field> VALUE ...]   (every option and config field below)",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
    epilog_fn=common._tasks_epilog(EXPERIMENT),
  )
  p.add_argument("--task", default=None, help="task, env 'dmc/<task>' (default cheetah-run)")
  p.add_argument("--env", default=None, help="full env name instead of --task (toy/reach)")
  p.add_argument("--algo", default=None, choices=sac_config.ALGOS, help="algorithm (default mfsc)")
  p.add_argument(
    "--preset",
    default="paper",
    choices=tuple(sac_config.PRESETS),
    help="starting values of the config (default paper; tiny: a CPU demo on toy/reach)",
  )
  p.add_argument("--seeds", type=int, default=None, help="agents trained in one program")
  p.add_argument(
    "--set", action="append", default=[], metavar="FIELD=VALUE", help="any config field"
  )
  common.add_run_flags(p, unit="chunk")
  common.add_config_flags(
    p,
    SACConfig,
    _preset("paper"),
    presets={k: _preset(k) for k in sac_config.PRESETS if k != "paper"},
    title="config fields (defaults: --preset paper; also --set field=value)",
  )
  return p


def resolve_config(args) -> Tuple[SACConfig, Tuple[str, ...]]:
  """Preset + flags -> (config, the fields set explicitly)."""
  explicit: Dict[str, Any] = common.parse_set(args.set, SACConfig)
  explicit.update(common.config_flags(args, SACConfig))
  if args.algo is not None:
    explicit["algo"] = args.algo
  if args.seeds is not None:
    explicit["num_seeds"] = args.seeds
  if args.env is not None and args.task is not None:
    raise ConfigError("give either --task or --env, not both")
  if args.env is not None:
    explicit["env"] = args.env
  elif args.task is not None:
    explicit["env"] = EXPERIMENT.env_prefix + args.task
  values = {**_preset(args.preset), **explicit}
  if values.get("env", "").startswith("dmc/") and "camera" not in explicit:
    values["camera"] = None  # a preset's toy camera: a dmc env renders its camera 0
  return SACConfig(**values), tuple(explicit)


def describe(cfg: SACConfig) -> str:
  """The run's budget and schedule in one line: chunks, agent and simulator steps per seed,
  the random phase and the update-to-data ratio."""
  ar = sac_config.action_repeat(cfg)
  return (
    f"{cfg.total_sim_steps:,} simulator steps per seed = {cfg.total_agent_steps:,} agent steps "
    f"x action repeat {ar}: {cfg.num_chunks} chunks x {cfg.steps_per_chunk} agent steps "
    f"({cfg.num_envs} worlds x {cfg.chunk_steps} steps) x {cfg.num_seeds} seeds; random actions "
    f"for the first {cfg.random_sim_steps:,} simulator steps ({cfg.random_agent_steps:,} agent "
    f"steps); {cfg.updates_per_chunk} updates of {cfg.batch_size} per chunk: update-to-data "
    f"ratio {cfg.utd:g}"
  )


def cpu_warning(cfg: SACConfig) -> Optional[str]:
  """One line for a run on the CPU backend (None on an accelerator)."""
  if jax.default_backend() != "cpu":
    return None
  if cfg.env.startswith("toy/"):
    return common.CPU_WARNING.format(
      speed="100", what=f"{cfg.env} at the tiny preset's sizes", pointer="--preset tiny"
    )
  return common.CPU_WARNING.format(
    speed="a few",
    what=f"{cfg.env} from pixels (MJX physics + ray-traced frames; days per 100k)",
    pointer="for a quick CPU run use --env toy/reach --preset tiny",
  )


def main(argv: Optional[Sequence[str]] = None) -> int:
  own = interrupts.current() is None  # the __main__ block installs it before jax
  intr = interrupts.install()
  try:
    return _main(argv, intr)
  finally:
    if own:
      interrupts.release()


def _main(argv, intr: interrupts.Interrupts) -> int:
  args = build_parser().parse_args(argv)  # bad flags / choices: one error line, exit 2
  intr.ensure_handlers()
  try:
    if args.resume_step is not None and not args.resume:
      raise ConfigError("--resume-step needs --resume RUN_DIR")
    cfg, explicit = resolve_config(args)
    if args.resume:
      run_dir = args.resume.rstrip("/")
      saved = sac_config.load_run_config(run_dir)
      bad = [
        k
        for k in explicit
        if k not in sac_config.RESUME_MUTABLE and getattr(saved, k) != getattr(cfg, k)
      ]
      if bad:
        raise ConfigError(
          f"--resume keeps the run's config; only {', '.join(sac_config.RESUME_MUTABLE)} "
          f"may change (got {', '.join(bad)})"
        )
      cfg = saved.replace(
        **{k: getattr(cfg, k) for k in explicit if k in sac_config.RESUME_MUTABLE}
      )
      common.check_resume_steps(run_dir, args.resume_step)
    sac_config.validate(cfg, explicit)
    common.check_env(EXPERIMENT, cfg, task=None if args.resume else args.task)
    if args.resume is None:
      run_dir = common.new_run_dir(args, cfg)
      if os.path.exists(os.path.join(run_dir, "config.json")) and not args.dry_run:
        raise ConfigError(f"run directory {run_dir} exists; use --resume {run_dir} or --name")
  except ConfigError as e:
    return common._error(PROG, str(e))
  print(json.dumps({"run_dir": run_dir, "config": cfg.to_dict()}, indent=1, default=list))
  print(describe(cfg), flush=True)
  if args.dry_run:
    return 0
  warning = cpu_warning(cfg)
  if warning:
    print(warning, file=sys.stderr, flush=True)
  try:
    return _run(args, cfg, run_dir, resume=args.resume is not None, intr=intr)
  except ConfigError as e:
    return common._error(PROG, str(e))


def _run(args, cfg: SACConfig, run_dir: str, resume: bool, intr: interrupts.Interrupts) -> int:
  if args.compile_cache:
    jax.config.update("jax_compilation_cache_dir", args.compile_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  from mfsc_jax import sac  # the training code only after the config is valid

  try:
    env = envs.make(cfg.env, **sac_config.env_options(cfg))
    trainer = sac.make_train(cfg, env)
  except (TypeError, ValueError) as e:
    opts = sac_config.env_options(cfg)
    raise ConfigError(f"cannot train on env {cfg.env!r} with {opts}: {e}") from None
  intr.ensure_handlers()  # after the env family's imports
  if not resume:  # the run directory only once the env and learner could be built
    created = not os.path.exists(run_dir)
    os.makedirs(run_dir, exist_ok=True)
    if created:  # stopped before the first checkpoint: the name stays free
      intr.on_exit_now.append(lambda: shutil.rmtree(run_dir, ignore_errors=True))
    sac_config.save_run_config(run_dir, cfg, env.views, sys.argv, args.preset)
  key = jax.random.PRNGKey(cfg.seed)
  ckpt = ckpt_lib.Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.keep_checkpoints)
  host: Dict[str, Any] = {"wall_time": 0.0}
  if resume:
    state, host, _ = common.restore_for_resume(
      ckpt, jax.eval_shape(trainer.init, key), run_dir, args.resume_step, "chunk"
    )
    print(f"resumed from chunk {int(state.chunk)}", flush=True)
    intr.checkpoint_done(int(state.chunk))
  else:
    state = trainer.init(key)
  log = common.MetricsLog(run_dir, cfg.num_seeds)
  chunk = int(state.chunk)
  if resume:
    log.truncate_after(chunk)

  per_chunk = cfg.steps_per_chunk
  repeat = sac_config.action_repeat(cfg)
  bar = None
  if not args.no_progress:
    bar = tqdm(
      total=cfg.num_chunks * per_chunk * repeat,
      initial=chunk * per_chunk * repeat,
      unit="step",
      unit_scale=True,
      desc="simulator steps/seed",
      dynamic_ncols=True,
    )
  say = (lambda msg: tqdm.write(msg, file=sys.stderr)) if bar is not None else common._stderr
  wall0, t_start = float(host.get("wall_time", 0.0)), time.time()

  def save(c):
    intr.enter("checkpoint")
    wall = wall0 + time.time() - t_start
    host = {"wall_time": wall, "env_steps": c * per_chunk, "sim_steps": c * per_chunk * repeat}
    ckpt.save(c, state, host=host, wait=False)
    ckpt.wait_written()
    intr.hold("checkpoint")
    ckpt.wait()
    intr.checkpoint_done(c)

  last_ckpt, code, first = chunk, 0, True
  try:
    while chunk < cfg.num_chunks and not intr.requested.is_set():
      if first:
        say("compiling the training program, then running its first chunk (minutes on CPU)")
        intr.enter("compile")
        intr.hold("compile")
      else:
        intr.enter("chunk", iteration=chunk + 1)
      t0 = time.time()
      state, metrics = trainer.train_chunk(state)
      metrics = jax.tree.map(np.asarray, metrics)  # blocks until the chunk is done
      dt = time.time() - t0
      if not first:
        intr.chunk_done()
      intr.enter("host")
      chunk += 1
      sps = per_chunk * cfg.num_seeds / dt
      metrics["updates_per_s"] = np.full((cfg.num_seeds,), cfg.updates_per_chunk / dt)
      metrics["sim_steps"] = np.full((cfg.num_seeds,), chunk * per_chunk * repeat)
      log.write(chunk, chunk * per_chunk, sps, wall0 + time.time() - t_start, metrics)
      ret = metrics["episode_return"]
      post = {"sps": f"{sps:,.0f}", "utd": f"{cfg.utd:g}"}
      if np.any(~np.isnan(ret)):
        post["ret"] = f"{np.nanmean(ret):.1f}"
      if np.any(~np.isnan(metrics["alpha"])):
        post["alpha"] = f"{np.nanmean(metrics['alpha']):.3f}"
      if bar is not None:
        bar.set_postfix(post, refresh=False)
        bar.update(per_chunk * repeat)
      else:
        say(
          f"chunk {chunk}/{cfg.num_chunks} ({chunk * per_chunk} agent steps = "
          f"{chunk * per_chunk * repeat} simulator steps per seed, {dt:.1f} s"
          f"{' incl. compile' if first else ''}): " + ", ".join(f"{k} {v}" for k, v in post.items())
        )
      first = False
      if cfg.checkpoint_every and chunk - last_ckpt >= cfg.checkpoint_every:
        save(chunk)
        last_ckpt = chunk
    if chunk not in ckpt.all_steps():
      save(chunk)
    intr.enter("done")
    if intr.requested.is_set() and chunk < cfg.num_chunks:
      say(
        f"saved checkpoint at chunk {chunk} in {run_dir}/checkpoints; "
        f"continue with --resume {run_dir}"
      )
      code = interrupts.EXIT_CODE
  finally:
    if bar is not None:
      bar.close()
    log.close()
    ckpt.close()
  return code


if __name__ == "__main__":
  sys.exit(main())
