"""The robot double on its own (no server): LeRobot's view of its features, its
observations and its state integration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("lerobot")

import robot_double  # noqa: E402
from lerobot.async_inference.helpers import map_robot_keys_to_lerobot_features  # noqa: E402
from lerobot.robots import make_robot_from_config  # noqa: E402
from lerobot.robots.config import RobotConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def test_registered_and_built_by_lerobot():
    assert RobotConfig.get_choice_class("vla_double") is robot_double.VlaDoubleConfig
    robot = make_robot_from_config(robot_double.VlaDoubleConfig())
    assert isinstance(robot, robot_double.VlaDouble)
    assert robot.config.type == "vla_double"


def test_default_matches_the_demo_policy():
    cfg = robot_double.config_for_policy(REPO / "models" / "demo")
    assert cfg.camera_names == ["scene", "wrist"] and (cfg.camera_height, cfg.camera_width) == (64, 64)
    assert len(cfg.motors) == 4 and cfg.extra_action_motors == []
    d = robot_double.VlaDoubleConfig()
    assert (d.camera_names, d.camera_height, d.camera_width, len(d.motors)) == (["scene", "wrist"], 64, 64, 4)


def test_lerobot_features_of_the_fixture_double():
    cfg = robot_double.config_for_policy(REPO / "tests" / "fixtures" / "lerobot" / "pi0", camera_hw=(96, 128))
    robot = robot_double.VlaDouble(cfg)
    feats = map_robot_keys_to_lerobot_features(robot)
    assert feats == {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"joint_{i}.pos" for i in range(6)]},
        "observation.images.top": {"dtype": "image", "shape": (96, 128, 3),
                                   "names": ["height", "width", "channels"], "info": {"is_depth_map": False}},
        "observation.images.wrist": {"dtype": "image", "shape": (96, 128, 3),
                                     "names": ["height", "width", "channels"], "info": {"is_depth_map": False}},
    }
    assert list(robot.action_features) == [f"joint_{i}.pos" for i in range(6)] + ["extra_0.pos"]


def test_observations_are_deterministic_and_drift():
    cfg = robot_double.VlaDoubleConfig(camera_height=96, camera_width=128)
    a, b = robot_double.VlaDouble(cfg), robot_double.VlaDouble(cfg)
    a.connect()
    b.connect()
    oa, ob = a.get_observation(), b.get_observation()
    assert set(oa) == {"joint_0.pos", "joint_1.pos", "joint_2.pos", "joint_3.pos", "scene", "wrist"}
    assert all(type(oa[f"joint_{i}.pos"]) is float for i in range(4))
    img = oa["scene"]
    assert img.shape == (96, 128, 3) and img.dtype == np.uint8
    assert np.array_equal(img, ob["scene"])
    assert not np.array_equal(oa["scene"], oa["wrist"])
    later = a.get_observation()["scene"]
    diff = np.abs(later.astype(int) - img.astype(int))
    assert 0 < diff.mean() < 10  # gradual


def test_send_action_integrates_and_records():
    cfg = robot_double.VlaDoubleConfig(action_gain=0.5, state_limit=2.0)
    r = robot_double.VlaDouble(cfg)
    r.connect()
    act = {f"joint_{i}.pos": 1.0 for i in range(4)}
    r.send_action(act)
    assert r.get_observation()["joint_0.pos"] == 0.5
    for _ in range(10):
        r.send_action(act)
    assert r.get_observation()["joint_0.pos"] == 2.0  # clipped
    assert [e.index for e in r.executed] == list(range(11))
    assert r.executed[0].values == act and r.executed[0].state_after == [0.5] * 4
    w = robot_double.VlaDouble(robot_double.VlaDoubleConfig(state_limit=2.0, bound_mode="wrap"))
    w.connect()
    for _ in range(3):
        w.send_action(act)
    assert w.get_observation()["joint_0.pos"] == -1.0  # 3 wraps into [-2, 2)
    r.disconnect()
    r.send_action(act)  # after RobotClient.stop(): tolerated, not recorded
    assert len(r.executed) == 11 and r.calls_after_disconnect == 1
