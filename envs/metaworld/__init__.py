"""Meta-World v3 tasks of the paper on MuJoCo MJX (Warp): ``envs.make("metaworld/<task>", ...)``.

Tasks: box-close, drawer-close, hammer, peg-unplug-side, push-wall, window-open.
See envs/metaworld/env.py (API) and docs/METAWORLD.md (model changes, buffers, parity).
"""

import functools

from envs.core import register
from envs.metaworld.tasks import TASKS


def _factory(task, **options):
  from envs.metaworld.env import MetaWorldEnv  # lazy: imports mujoco-warp

  num_envs = options.pop("num_envs", 16)
  return MetaWorldEnv(task, num_envs, **options)


for _t in TASKS:
  register(f"metaworld/{_t}", functools.partial(_factory, _t))
