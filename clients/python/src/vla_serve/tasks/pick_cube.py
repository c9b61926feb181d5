"""Pick up the named cube: a MuJoCo table-top task with three coloured cubes.

One scene, three instructions ("pick up the red cube", "... green ...", "... blue ..."):
the prompt decides which cube, so a policy that ignores it succeeds about one time in
three. The cubes' positions are drawn per episode and reach the policy only through its
two cameras (a fixed scene camera and a camera on the gripper), and the gripper starts
anywhere above them; the state it gets is the gripper's own: its position and how far
its fingers are open. The gripper is a Cartesian gantry (three slide joints under
position control, two fingers on slides), so an action is a move: ``[dx, dy, dz, grip]``,
where the gripper should go from where it is (metres, at most ``MAX_MOVE`` per axis and
step) and how closed its fingers should be (0 open, 1 closed).

Episodes are deterministic from their seed: the same seed gives the same scene and
instruction whatever answers the actions, so runs with different serving settings are
paired episode by episode. Success is geometric: the named cube is held at least
``LIFT`` above the table. The scripted expert (``expert_action``) uses the cubes' true
poses, which the policy never sees.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

COLOURS = {"red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.15), "blue": (0.1, 0.25, 0.9)}
CAMERAS = ("scene", "wrist")
HALF = 0.02  # cube half-size (m)
LIFT = 0.05  # success: the cube's centre this far above its resting height
CONTROL_HZ = 10
SUBSTEPS = 50  # physics steps of 2 ms per control step
MAX_STEPS = 60
# Where cubes are placed (x, y ranges, m) and how far apart their centres must be.
AREA = ((-0.12, 0.12), (-0.1, 0.1))
MIN_GAP = 0.075
# Where the gripper starts (x, y, z ranges, m): anywhere above the cubes' area, high
# enough that its fingers clear them. A start drawn this wide, rather than one home
# pose, puts the states a policy drifts into (past a cube, at the edge) in the data.
START = ((-0.14, 0.14), (-0.14, 0.12), (0.09, 0.15))
# The height at which the fingers surround a cube, and the expert's travel height.
GRASP_Z = 0.032
ABOVE_Z = 0.09
STEP_LEN = 0.03  # most the expert moves the gripper per control step (m)
MAX_MOVE = 0.05  # an action's displacement is clipped to this per axis (m)

_CUBES = "\n".join(
    f"""    <body name="{name}" pos="0 0 {HALF}">
      <freejoint name="{name}"/>
      <geom name="{name}" type="box" size="{HALF} {HALF} {HALF}" rgba="{r} {g} {b} 1" mass="0.04"
            friction="1.5 0.02 0.001" condim="4"/>
    </body>"""
    for name, (r, g, b) in COLOURS.items()
)

XML = f"""
<mujoco model="pick_cube">
  <option timestep="0.002" integrator="implicitfast"/>
  <visual>
    <global offwidth="320" offheight="320"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <asset>
    <texture name="wood" type="2d" builtin="checker" rgb1="0.62 0.55 0.45" rgb2="0.58 0.51 0.42"
             width="64" height="64"/>
    <material name="table" texture="wood" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0.2 -0.3 0.8" dir="-0.2 0.3 -0.8" diffuse="0.4 0.4 0.4"/>
    <geom name="table" type="plane" size="0.3 0.3 0.01" material="table"/>
    <camera name="scene" pos="0 -0.3 0.36" xyaxes="1 0 0 0 0.765 0.644" fovy="48"/>
    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="-0.2 0.2" damping="2"/>
      <joint name="y" type="slide" axis="0 1 0" range="-0.2 0.2" damping="2"/>
      <joint name="z" type="slide" axis="0 0 1" range="0.025 0.25" damping="2"/>
      <geom name="palm" type="box" size="0.012 0.04 0.01" pos="0 0 0.035" rgba="0.25 0.25 0.28 1" mass="0.3"
              group="3"/>
      <geom name="mast" type="cylinder" size="0.008 0.08" pos="0 0 0.125" rgba="0.35 0.35 0.38 1" mass="0.05"
              group="3" contype="0" conaffinity="0"/>
      <camera name="wrist" pos="0 -0.05 0.09" xyaxes="1 0 0 0 0.874 0.486" fovy="80"/>
      <body name="left" pos="0 0.033 0" gravcomp="1">
        <joint name="left" type="slide" axis="0 -1 0" range="0 0.03" damping="1"/>
        <geom type="box" size="0.011 0.005 0.025" rgba="0.8 0.8 0.8 1" mass="0.02"
              friction="1.5 0.02 0.001" condim="4"/>
      </body>
      <body name="right" pos="0 -0.033 0" gravcomp="1">
        <joint name="right" type="slide" axis="0 1 0" range="0 0.03" damping="1"/>
        <geom type="box" size="0.011 0.005 0.025" rgba="0.8 0.8 0.8 1" mass="0.02"
              friction="1.5 0.02 0.001" condim="4"/>
      </body>
    </body>
{_CUBES}
  </worldbody>
  <equality>
    <joint joint1="left" joint2="right"/>
  </equality>
  <actuator>
    <position name="x" joint="x" kp="800" kv="60" ctrlrange="-0.2 0.2"/>
    <position name="y" joint="y" kp="800" kv="60" ctrlrange="-0.2 0.2"/>
    <position name="z" joint="z" kp="800" kv="60" ctrlrange="0.025 0.25"/>
    <position name="grip" joint="left" kp="150" kv="4" ctrlrange="0 0.03"/>
  </actuator>
</mujoco>
"""

PROMPTS = {c: f"pick up the {c} cube" for c in COLOURS}
FINGER_TRAVEL = 0.03


class PickCube:
    """The task's simulator. ``reset(seed)``, then ``observation()`` / ``step(action)``
    until ``done``; ``success()`` says whether the named cube is up."""

    cameras = CAMERAS
    state_names = ("x", "y", "z", "grip")
    action_names = ("dx", "dy", "dz", "grip")
    max_steps = MAX_STEPS
    control_hz = CONTROL_HZ

    def __init__(self, image_size: int = 64) -> None:
        self.model = mujoco.MjModel.from_xml_string(XML)
        self.data = mujoco.MjData(self.model)
        self.image_size = image_size
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._options = mujoco.MjvOption()
        self.target = "red"
        self.steps = 0
        self._phase = "above"
        self._grip_steps = 0
        self._first_grasp: str | None = None

    # -- episode ----------------------------------------------------------------------
    def reset(self, seed: int) -> dict:
        """The episode of this seed: cube positions and the instruction from one RNG."""
        rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        names = list(COLOURS)
        self.target = names[int(rng.integers(len(names)))]
        placed: list[np.ndarray] = []
        while len(placed) < len(names):
            p = np.array([rng.uniform(*AREA[0]), rng.uniform(*AREA[1])])
            if all(np.linalg.norm(p - q) >= MIN_GAP for q in placed):
                placed.append(p)
        for name, p in zip(names, placed):
            adr = self.model.jnt_qposadr[self.model.joint(name).id]
            yaw = rng.uniform(-0.4, 0.4)
            self.data.qpos[adr : adr + 7] = [p[0], p[1], HALF, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        home = np.array([rng.uniform(*r) for r in START])
        for i, axis in enumerate("xyz"):
            self.data.qpos[self.model.jnt_qposadr[self.model.joint(axis).id]] = home[i]
        self.data.ctrl[:] = [*home, 0.0]
        mujoco.mj_forward(self.model, self.data)
        self.steps = 0
        self._phase = "above"
        self._grip_steps = 0
        self._first_grasp = None
        self._settle(10)
        return self.observation()

    def _settle(self, n: int) -> None:
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)

    @property
    def prompt(self) -> str:
        return PROMPTS[self.target]

    def step(self, action, observe: bool = True) -> dict | None:
        """Applies one move ``[dx, dy, dz, grip]`` for one control period (1 / 10 s),
        and answers the observation after it (rendering it only when ``observe``)."""
        a = np.asarray(action, dtype=np.float64).ravel()
        if a.shape[0] < 4 or not np.all(np.isfinite(a[:4])):
            raise ValueError(f"an action is 4 finite numbers [dx, dy, dz, grip], got {action!r}")
        if self._first_grasp is None and a[3] > 0.5:
            self._first_grasp = self._nearest_cube()
        lo, hi = self.model.actuator_ctrlrange[:3].T
        self.data.ctrl[:3] = np.clip(self.hand_pos() + np.clip(a[:3], -MAX_MOVE, MAX_MOVE), lo, hi)
        self.data.ctrl[3] = float(np.clip(a[3], 0.0, 1.0)) * FINGER_TRAVEL
        self._settle(SUBSTEPS)
        self.steps += 1
        return self.observation() if observe else None

    @property
    def done(self) -> bool:
        return self.steps >= self.max_steps or self.success()

    def cube_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def hand_pos(self) -> np.ndarray:
        return np.array([self.data.joint(a).qpos[0] for a in "xyz"])

    def success(self) -> bool:
        return bool(self.cube_pos(self.target)[2] >= HALF + LIFT)

    def _nearest_cube(self) -> str:
        hand = self.hand_pos()[:2]
        return min(COLOURS, key=lambda c: float(np.linalg.norm(self.cube_pos(c)[:2] - hand)))

    def outcome(self) -> str:
        """How the episode went, for telling failures apart: "success", or what the
        fingers did first: "wrong cube" (they first closed nearest another cube),
        "missed" (nearest the instructed one, which is not up) or "never closed"."""
        if self.success():
            return "success"
        if self._first_grasp is None:
            return "never closed"
        return "missed" if self._first_grasp == self.target else "wrong cube"

    # -- what the policy sees ---------------------------------------------------------
    def state(self) -> np.ndarray:
        grip = self.data.joint("left").qpos[0] / FINGER_TRAVEL
        return np.array([*self.hand_pos(), grip], dtype=np.float32)

    def render(self, camera: str, size: int | None = None) -> np.ndarray:
        size = size or self.image_size
        renderer = self._renderers.get(size)
        if renderer is None:
            renderer = self._renderers[size] = mujoco.Renderer(self.model, size, size)
        # The palm and mast (geom group 3) show in the scene view only: from the wrist
        # they would hide what is between the fingers.
        self._options.geomgroup[3] = camera == "scene"
        renderer.update_scene(self.data, camera=camera, scene_option=self._options)
        return renderer.render().copy()

    def observation(self) -> dict:
        return {
            "images": {c: self.render(c) for c in CAMERAS},
            "state": self.state(),
            "prompt": self.prompt,
        }

    def video_frame(self, size: int = 240) -> np.ndarray:
        """Both cameras side by side, larger than the policy sees them, for videos."""
        return np.concatenate([self.render(c, size) for c in CAMERAS], axis=1)

    # -- the scripted expert ----------------------------------------------------------
    @property
    def expert_phase(self) -> str:
        """Where the expert is: "above" (travelling over the cube), "down", "close", "lift"."""
        return self._phase

    def expert_action(self) -> np.ndarray:
        """The next move from the true cube pose: above it, down, close, lift. A
        feedback law on the measured gripper position, so it also corrects states a
        policy (or injected noise) led it into."""
        hand = self.hand_pos()
        cube = self.cube_pos(self.target)
        grip = self.state()[3]
        xy_err = np.linalg.norm(cube[:2] - hand[:2])
        if self._phase == "above" and xy_err < 0.006 and abs(hand[2] - ABOVE_Z) < 0.02:
            self._phase = "down"
        if self._phase == "down" and hand[2] < GRASP_Z + 0.006:
            self._phase = "close"
        if self._phase == "close" and grip > 0.25:
            self._grip_steps += 1
            if self._grip_steps >= 2:
                self._phase = "lift"
        if self._phase in ("down", "close") and xy_err > 0.015:
            self._phase = "above"  # the cube moved away: start over from above it
            self._grip_steps = 0
        if self._phase == "lift" and grip < 0.1 and cube[2] < HALF + 0.01:
            self._phase = "above"  # nothing in the fingers
            self._grip_steps = 0
        if self._phase == "above":
            z = ABOVE_Z if xy_err < 0.03 or hand[2] >= ABOVE_Z - 0.01 else max(hand[2], ABOVE_Z)
            goal, closed = np.array([cube[0], cube[1], z]), 0.0
        elif self._phase == "down":
            goal, closed = np.array([cube[0], cube[1], GRASP_Z - 0.004]), 0.0
        elif self._phase == "close":
            goal, closed = np.array([cube[0], cube[1], GRASP_Z - 0.004]), 1.0
        else:
            goal, closed = np.array([cube[0], cube[1], GRASP_Z + LIFT + 0.05]), 1.0
        delta = goal - hand
        n = np.linalg.norm(delta)
        if n > STEP_LEN:
            delta *= STEP_LEN / n
        return np.array([*delta, closed], dtype=np.float32)

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
