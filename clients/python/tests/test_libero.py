"""The LIBERO task's own logic against a scripted stand-in for LIBERO: the quaternion
conversion, which task and initial state a seed picks, the observation's layout, and
that the cameras an observation sends are rendered from the current state. The last test
runs the real benchmark and is skipped where LIBERO is not installed."""

import math
import sys
import types

import numpy as np
import pytest

from vla_serve.tasks.libero import DO_NOTHING, SETTLE_STEPS, SOURCES, LiberoTask, quat_to_axis_angle

SIZE = 4
GRIPPER = np.array([0.04, -0.04])
# 90 degrees about z, as robosuite's (x, y, z, w).
QUAT = np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])


class Robosuite:
    """The robosuite environment under LIBERO's wrapper: a camera switched on holds zeros
    until it is sampled (here only by a forced update), as robosuite's observables do."""

    def __init__(self):
        self.on = {name: True for name in SOURCES.values()}
        self.pos = np.zeros(3)
        self.t = 0
        self.renders = []

    def modify_observable(self, name, attribute, value):
        assert attribute == "enabled"
        self.on[name] = value

    def frame(self, name):
        """Pixel (0, 0) holds the step it was rendered at, (0, 1) which camera it is."""
        self.renders.append((name, self.t))
        img = np.zeros((SIZE, SIZE, 3), np.uint8)
        img[0, 0] = self.t
        img[0, 1] = list(SOURCES.values()).index(name) + 1
        return img

    def _get_observations(self, force_update=False):
        obs = {"robot0_eef_pos": self.pos.copy(), "robot0_eef_quat": QUAT, "robot0_gripper_qpos": GRIPPER}
        for name, on in self.on.items():
            if on:
                obs[name] = self.frame(name) if force_update else np.zeros((SIZE, SIZE, 3))
        return obs


class Env:
    """LIBERO's OffScreenRenderEnv: each step moves the end effector by dx / 100; it
    succeeds past x = 0.055."""

    def __init__(self, bddl_file_name, camera_heights, camera_widths):
        self.bddl, self.env, self.init_state = bddl_file_name, Robosuite(), None

    def seed(self, seed):
        pass

    def reset(self):
        self.env.t, self.env.pos = 0, np.zeros(3)
        return self.env._get_observations()

    def set_init_state(self, state):
        self.init_state = tuple(state)
        return self.env._get_observations(force_update=True)

    def step(self, action):
        self.env.t += 1
        self.env.pos = self.env.pos + np.array(action[:3]) / 100
        return self.env._get_observations(), 0.0, False, {}

    def check_success(self):
        return self.env.pos[0] > 0.055

    def close(self):
        pass


class Suite:
    """Ten tasks of 50 initial states; state k of task i is (i, k)."""

    n_tasks = 10

    def get_task(self, i):
        return types.SimpleNamespace(language=f"task {i}", problem_folder="suite", bddl_file=f"{i}.bddl")

    def get_task_init_states(self, i):
        return np.array([(i, k) for k in range(50)])


@pytest.fixture
def task(monkeypatch):
    benchmark = types.SimpleNamespace(get_benchmark=lambda name: lambda task_order_index: Suite())
    pkg = types.ModuleType("libero.libero")
    pkg.benchmark, pkg.get_libero_path = benchmark, lambda key: "/bddl"
    envs = types.ModuleType("libero.libero.envs")
    envs.OffScreenRenderEnv = Env
    monkeypatch.setitem(sys.modules, "libero", types.ModuleType("libero"))
    monkeypatch.setitem(sys.modules, "libero.libero", pkg)
    monkeypatch.setitem(sys.modules, "libero.libero.envs", envs)
    t = LiberoTask("libero_spatial", image_size=SIZE)
    yield t
    t.close()


def test_quat_to_axis_angle():
    np.testing.assert_allclose(quat_to_axis_angle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
    np.testing.assert_allclose(quat_to_axis_angle(QUAT), [0.0, 0.0, math.pi / 2], atol=1e-12)
    # Half a turn about x: w = 0.
    np.testing.assert_allclose(quat_to_axis_angle(np.array([1.0, 0.0, 0.0, 0.0])), [math.pi, 0.0, 0.0])
    # A w a rounding error past 1 is clipped, not a math domain error.
    np.testing.assert_allclose(quat_to_axis_angle(np.array([0.0, 0.0, 0.0, 1.0 + 1e-12])), np.zeros(3))


@pytest.mark.parametrize("seed, task_id, state", [(0, 0, 0), (9, 9, 0), (10, 0, 1), (23, 3, 2), (499, 9, 49), (500, 0, 0)])
def test_seed_picks_task_and_initial_state(task, seed, task_id, state):
    task.reset(seed)
    assert task.prompt == f"task {task_id}"
    assert task._env.bddl == f"/bddl/suite/{task_id}.bddl"
    assert task._env.init_state == (task_id, state)
    assert task.steps == 0 and not task.done


def test_observation_layout(task):
    obs = task.reset(0)
    assert set(obs) == {"images", "state", "prompt"} and obs["prompt"] == "task 0"
    assert list(obs["images"]) == ["agentview", "wrist"] == list(task.cameras)
    for k, img in enumerate(obs["images"].values()):
        assert img.dtype == np.uint8 and img.shape == (SIZE, SIZE, 3)
        # Rotated 180 degrees: the rendered (0, 0) and (0, 1) are now the bottom right.
        assert img[-1, -1, 0] == SETTLE_STEPS and img[-1, -2, 0] == k + 1
    assert obs["state"].dtype == np.float32
    np.testing.assert_allclose(obs["state"], [0, 0, 0, 0, 0, math.pi / 2, *GRIPPER], atol=1e-6)


def test_cameras_render_only_observed_steps(task):
    task.reset(0)
    robot = task._env.env
    # After the settle steps, exactly one render per camera: the first observation's.
    assert robot.renders == [(name, SETTLE_STEPS) for name in SOURCES.values()]
    assert task.step([1, 0, 0, 0, 0, 0, -1], observe=False) is None
    assert len(robot.renders) == 2
    obs = task.step([2, 0, 0, 0, 0, 0, -1])  # clipped to 1
    assert [t for _, t in robot.renders[2:]] == [SETTLE_STEPS + 2] * 2
    assert all(img[-1, -1, 0] == SETTLE_STEPS + 2 for img in obs["images"].values())
    np.testing.assert_allclose(obs["state"][:3], [0.02, 0, 0], atol=1e-6)
    np.testing.assert_array_equal(task.video_frame(), obs["images"]["agentview"])
    assert not any(robot.on.values())


def test_success_ends_episode(task):
    task.reset(0)
    for _ in range(5):
        task.step([1, 0, 0, 0, 0, 0, 1], observe=False)
    assert not task.done
    task.step([1, 0, 0, 0, 0, 0, 1], observe=False)
    assert task.success() and task.done and task.steps == 6
    task.reset(1)
    assert not task.success()


def test_real_libero_observation():
    pytest.importorskip("libero.libero")
    t = LiberoTask("libero_spatial", image_size=64)
    try:
        obs = t.reset(0)
        for img in obs["images"].values():
            assert img.dtype == np.uint8 and img.shape == (64, 64, 3) and img.std() > 0
        assert obs["state"].shape == (8,)
        obs = t.step(DO_NOTHING)
        assert all(img.std() > 0 for img in obs["images"].values())
    finally:
        t.close()
