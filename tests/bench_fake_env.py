"""A small MuJoCo env with the rig's camera names, for benchmark tests whose worker processes
should not pay metaworld's and jax's imports: a box pushed on a plane, one actuator, cameras
view1-3. Imported by spawn workers, so it imports only numpy and mujoco."""

import mujoco
import numpy as np

XML = """
<mujoco>
  <worldbody>
    <light pos="0 0 2"/>
    <geom type="plane" size="1 1 0.1" rgba="0.3 0.5 0.3 1"/>
    <body name="box" pos="0 0 0.1">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <geom type="box" size="0.1 0.1 0.1" rgba="0.8 0.2 0.2 1"/>
    </body>
    <camera name="view1" pos="0 -1 0.5" xyaxes="1 0 0 0 0.5 1"/>
    <camera name="view2" pos="1 0 0.5" xyaxes="0 1 0 -0.5 0 1"/>
    <camera name="view3" pos="0 0 1.5" xyaxes="1 0 0 0 1 0"/>
  </worldbody>
  <actuator><motor joint="slide" gear="1"/></actuator>
</mujoco>
"""


class BoxEnv:
  """gymnasium-style reset/step; ``step(a)`` sets ctrl = a[0] and runs 5 mj_steps."""

  def __init__(self, index: int):
    self.model = mujoco.MjModel.from_xml_string(XML)
    self.data = mujoco.MjData(self.model)
    self.index = index

  def reset(self):
    mujoco.mj_resetData(self.model, self.data)
    mujoco.mj_forward(self.model, self.data)
    return np.zeros(3), {}

  def step(self, action):
    self.data.ctrl[0] = float(action[0])
    for _ in range(5):
      mujoco.mj_step(self.model, self.data)
    return np.zeros(3), float(self.data.qpos[0]), False, False, {"success": 0.0}


class BoxFactory:
  """Picklable ``factory(i) -> BoxEnv`` for ``benchmarks.conventional.VecEnv``."""

  def __call__(self, index: int) -> BoxEnv:
    return BoxEnv(index)
