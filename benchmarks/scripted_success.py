"""Full scripted-expert check: metaworld's policies on our MJX tasks vs native metaworld.

For each task: ``--episodes`` worlds (default 20) of one batched env (``episode_length`` 500,
MT1 task vectors), metaworld's scripted policy run on our 39-D ``obs["state"]``; success = any
step with ``info["success"]``. The same MT1 task indices are run natively (metaworld 3.0.0 on
C MuJoCo). Pass criterion: MJX success rate >= 0.9 x native. Also records the largest contact
count per world and constraint rows seen (buffer sizing, docs/METAWORLD.md).

``python -m benchmarks.scripted_success [--tasks ...] [--episodes 20] [--out res.json]``
(meant for the GPU machine; on CPU use e.g. ``--tasks drawer-close --episodes 2 --steps 120``).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.metaworld.env import MetaWorldEnv
from envs.metaworld.native import make_native, scripted_policy
from envs.metaworld.tasks import TASKS, mt1_rand_vecs  # TASKS: the paper's six


def run_mjx(task, episodes, steps, seed, solver_iterations=None):
  kw = (
    {}
    if solver_iterations is None
    else dict(solver_iterations=solver_iterations, ls_iterations=solver_iterations)
  )
  env = MetaWorldEnv(task, episodes, render=False, episode_length=500, **kw)
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  s = reset(jax.random.PRNGKey(seed))
  table = mt1_rand_vecs(task, 0)
  rv = np.asarray(s.info["episode"]["rand_vec"])
  idx = [int(np.argmin(np.abs(table - r[None]).sum(1))) for r in rv]
  pols = [scripted_policy(task + "-v3") for _ in range(episodes)]
  first = np.full(episodes, -1)
  max_nacon = max_nefc = 0
  t = time.perf_counter()
  for k in range(steps):
    o = np.asarray(s.obs["state"], np.float64)
    a = np.stack([pols[i].get_action(o[i]) for i in range(episodes)]).astype(np.float32)
    s = step(s, jnp.asarray(a))
    suc = np.asarray(s.info["success"]) > 0
    first[(first < 0) & suc] = k + 1
    impl = s.data._impl
    if hasattr(impl, "nacon"):
      max_nacon = max(max_nacon, int(np.asarray(impl.nacon).max()))
    if hasattr(impl, "nefc"):
      max_nefc = max(max_nefc, int(np.asarray(impl.nefc).max()))
  return dict(
    success=float((first > 0).mean()),
    first=first.tolist(),
    task_indices=idx,
    seconds=time.perf_counter() - t,
    max_nacon_total=max_nacon,
    naconmax=env.contacts_per_world * episodes,
    max_nefc=max_nefc,
    njmax=env.njmax,
  )


def run_native(task, indices, steps):
  first = []
  for i in indices:
    env = make_native(task + "-v3", seed=0, task_index=i)
    obs, _ = env.reset()
    pol = scripted_policy(task + "-v3")
    f = -1
    for k in range(steps):
      obs, r, _, _, info = env.step(pol.get_action(obs))
      if info["success"] and f < 0:
        f = k + 1
    first.append(f)
  first = np.array(first)
  return dict(success=float((first > 0).mean()), first=first.tolist())


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
  p.add_argument("--episodes", type=int, default=20)
  p.add_argument("--steps", type=int, default=500)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--solver-iterations", type=int, default=None)
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  res = dict(device=str(jax.devices()[0]), tasks={})
  ok_all = True
  for task in a.tasks:
    m = run_mjx(task, a.episodes, a.steps, a.seed, a.solver_iterations)
    n = run_native(task, m["task_indices"], a.steps)
    ok = m["success"] >= 0.9 * n["success"]
    ok_all &= ok
    res["tasks"][task] = dict(mjx=m, native=n, pass_=ok)
    print(
      f"{task:16s} mjx {m['success']:.2f}  native {n['success']:.2f}  "
      f"{'PASS' if ok else 'FAIL'}  "
      f"contacts {m['max_nacon_total']}/{m['naconmax']}  nefc {m['max_nefc']}/{m['njmax']}  "
      f"({m['seconds']:.0f}s)",
      flush=True,
    )
  if a.out:
    with open(a.out, "w") as f:
      json.dump(res, f, indent=1)
  return 0 if ok_all else 1


if __name__ == "__main__":
  raise SystemExit(main())
