"""``dmc/<task>``: six DeepMind Control Suite tasks from pixels on MJX-Warp (docs/DESIGN.md).

Registered: ``dmc/cartpole-swingup``, ``dmc/cheetah-run``, ``dmc/finger-spin``,
``dmc/walker-walk``, ``dmc/reacher-easy``, ``dmc/ball_in_cup-catch``; ``envs.make("dmc/<task>",
num_envs=..., ...)`` builds :class:`DMCEnv` (options: its constructor's).

Model, reset distribution and reward come from MuJoCo Playground's MJX ports of the suite
(``mujoco_playground.dm_control_suite``, package ``playground`` 0.2.0); the camera, rendering,
action repeat, time limit and batching are ours. Pixels: camera 0 of the task's model (the one
the DrQ / CURL pixel benchmarks render), 84 x 84, through ``envs.render.BatchRenderer``.

Where this departs from dm_control's suite (``dm_control.suite``, native MuJoCo):

* Physics: Playground's models, tuned for MJX. Timesteps: finger 0.005 s (dm_control 0.01),
  reacher 0.005 s (0.02); the others as dm_control (cartpole 0.01, cheetah 0.01, walker 0.0025,
  ball_in_cup 0.002). Cartpole integrates with Euler (dm_control RK4), finger with implicitfast;
  Newton solver iterations cut to 1-4 per model; ``eulerdamp`` off. Control timesteps, and so
  the 1000-step episodes, are dm_control's. Finger's decorative cylinders do not collide;
  reacher's root decoration cylinder is removed (its pixels lack that small disc); finger's and
  reacher's targets are mocap bodies (the same positions).
* Rewards: Playground's ports of dm_control's rewards, evaluated on the forwarded state of
  every control step (tests/test_dmc_env.py checks them against dm_control on the same states).
* Observations: ``obs["state"]`` is dm_control's observation dict flattened in its key order;
  walker's ``height`` is the torso's z as in dm_control (Playground's port puts the torso's
  upright cosine there). Finger's ``touch`` is that of the current state; dm_control's lags one
  physics step (its legacy step leaves acceleration-stage sensors from before the last step).
* Resets: finger-spin and ball_in_cup-catch draw their start, as dm_control, rejecting
  configurations in contact, but from a table of 8192 such starts sampled natively once per env
  (``envs.dmc.tasks.collision_free_starts``); Playground starts the ball at rest at qpos 0 and
  does not reject finger starts in contact.
* Episodes end only at the time limit (or where the physics is no longer finite, as a
  termination with reward 0); dm_control raises on such physics instead.
* Frames: MJX-Warp's ray tracer, not OpenGL (envs/render/renderer.py lists the differences);
  sites and tendons are not drawn, so ball_in_cup's string (a tendon) and the few small sites
  dm_control's frames show (ball_in_cup's ball / cup anchors) are missing.
"""

from envs.core import register
from envs.dmc.env import TIME_LIMIT, DMCEnv
from envs.dmc.tasks import TASKS, Task, task

__all__ = ["DMCEnv", "TASKS", "TIME_LIMIT", "Task", "make", "task"]


def make(task: str, num_envs: int = 16, **options) -> DMCEnv:
  """``envs.make("dmc/<task>", num_envs=..., ...)`` entry point."""
  return DMCEnv(task, num_envs, **options)


def _factory(name):
  return lambda **options: DMCEnv(name, **options)


for _name in TASKS:
  register(f"dmc/{_name}", _factory(_name))
