"""A robot double for LeRobot 0.6.1's `RobotClient` (lerobot.async_inference.robot_client).

It is registered as robot type `vla_double` (`RobotConfig.register_subclass`), so an
unmodified `RobotClient` builds it from its config through `make_robot_from_config`,
exactly as it builds a real arm. Import this module as the top-level module
`robot_double` (put tests/lerobot_client on sys.path): LeRobot finds the `Robot` class
of a third-party config by stripping `Config` from the config class's name and looking
in the config's module's parent, which for a top-level module is the module itself.

What it gives the client:

- `observation_features`: one `float` per motor (`"<motor>.pos"`) and one
  `(height, width, 3)` tuple per camera, so LeRobot's `hw_to_dataset_features` turns it
  into `observation.state` (names in motor order) and `observation.images.<camera>`.
- `get_observation()`: the motor positions as Python floats (or numpy scalars, with
  `state_value_type`) and, per camera, a
  deterministic `H x W x 3` uint8 numpy array that changes gradually with the number of
  observations taken and with the state.
- `send_action(action)`: integrates the action into the state,
  `state += gain * action` (then clipped to, or wrapped into, +-`state_limit`), so the
  state keeps moving and LeRobot's server-side filter (an observation whose joint state
  is within L2 distance 1 of the last one run is skipped unless it must go) does not
  skip everything. Every executed action is recorded in `executed` (index, wall time,
  the values, the state after it) for tests to inspect.

Matching a policy: `camera_names`, `camera_height` / `camera_width`, `motors` and
`extra_action_motors` (action keys that are not part of the state, e.g. the fixture's
7th action dimension). `config_for_policy(dir)` reads a LeRobot policy directory's
config.json and returns a matching config:

- models/demo: cameras `scene`, `wrist` (64 x 64), state 4, action 4 (the defaults);
- tests/fixtures/lerobot/pi0: cameras `top`, `wrist` (32 x 32), state 6, action 7.

The camera size need not match the policy's: LeRobot's server resizes every image to
the policy's input feature shape (bilinear, no aspect-ratio padding) before its
preprocessor; e.g. 96 x 128 exercises that.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

try:  # LeRobot's own error type where it has one
    from lerobot.utils.errors import DeviceNotConnectedError
except ImportError:  # pragma: no cover
    class DeviceNotConnectedError(ConnectionError):
        pass


ROBOT_TYPE = "vla_double"


def _default_motors() -> list[str]:
    return ["joint_0", "joint_1", "joint_2", "joint_3"]


def _default_cameras() -> list[str]:
    return ["scene", "wrist"]


@RobotConfig.register_subclass(ROBOT_TYPE)
@dataclass(kw_only=True)
class VlaDoubleConfig(RobotConfig):
    # Named `camera_names`, not `cameras`: RobotConfig.__post_init__ treats a `cameras`
    # field as a dict of camera configs.
    camera_names: list[str] = field(default_factory=_default_cameras)
    camera_height: int = 64
    camera_width: int = 64
    # State (and action) keys are "<motor>.pos", in this order.
    motors: list[str] = field(default_factory=_default_motors)
    # Action keys beyond the state's (not integrated into the state), e.g. ["gripper"].
    extra_action_motors: list[str] = field(default_factory=list)
    # state += action_gain * action, per motor.
    action_gain: float = 1.0
    # |state| bound: "clip" to +-state_limit, or "wrap" into [-state_limit, state_limit).
    state_limit: float = 1000.0
    bound_mode: str = "clip"
    initial_state: list[float] | None = None
    # Seeds the camera patterns (two doubles with different seeds see different scenes).
    image_seed: int = 0
    # How far the pattern moves per observation (pixels) and per unit of state.
    image_drift_per_obs: float = 1.0
    image_drift_per_state: float = 4.0
    # How get_observation gives motor positions: "float" (Python floats, as LeRobot's
    # own arms do), or numpy scalars "float32" / "float64" (to test a server's unpickler).
    state_value_type: str = "float"

    def __post_init__(self):
        if self.calibration_dir is None:
            # Robot.__init__ creates it; keep it out of the user's HF cache.
            self.calibration_dir = Path(tempfile.gettempdir()) / "vla_double_calibration"
        super().__post_init__()
        if self.state_value_type not in ("float", "float32", "float64"):
            raise ValueError(f"state_value_type must be float, float32 or float64, got {self.state_value_type!r}")
        if self.bound_mode not in ("clip", "wrap"):
            raise ValueError(f"bound_mode must be 'clip' or 'wrap', got {self.bound_mode!r}")
        if self.initial_state is not None and len(self.initial_state) != len(self.motors):
            raise ValueError("initial_state needs one value per motor")
        if self.camera_height <= 0 or self.camera_width <= 0:
            raise ValueError("camera sizes must be positive")
        if len(set(self.motors) | set(self.extra_action_motors)) != len(self.motors) + len(self.extra_action_motors):
            raise ValueError("motor names must be unique")


@dataclass
class ExecutedAction:
    index: int  # 0, 1, 2, ... in execution order
    wall_time: float  # time.time() when send_action ran
    values: dict[str, float]  # the action as the client passed it
    state_after: list[float]
    timestep: int | None = None  # LeRobot's timestep of the action, filled in by the harness


class VlaDouble(Robot):
    config_class = VlaDoubleConfig
    name = ROBOT_TYPE

    def __init__(self, config: VlaDoubleConfig):
        super().__init__(config)
        self.config = config
        self._lock = threading.Lock()
        self._connected = False
        self._ever_connected = False
        self.state = np.array(
            config.initial_state if config.initial_state is not None else [0.0] * len(config.motors),
            dtype=np.float64,
        )
        self.executed: list[ExecutedAction] = []
        self.observations_taken = 0
        self.calls_after_disconnect = 0
        self.connect_calls = 0
        self.disconnect_calls = 0
        rng = np.random.default_rng(config.image_seed)
        h, w = config.camera_height, config.camera_width
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        self._grid = (yy, xx)
        # Per camera: a base phase and per-channel spatial frequencies.
        self._cam_params = {
            cam: (rng.uniform(0, 255, 3), rng.uniform(0.5, 3.0, (3, 2)) * (256.0 / max(h, w)))
            for cam in config.camera_names
        }

    # ---- features -------------------------------------------------------------------
    @property
    def _state_keys(self) -> list[str]:
        return [f"{m}.pos" for m in self.config.motors]

    @property
    def observation_features(self) -> dict:
        feats: dict[str, Any] = {k: float for k in self._state_keys}
        for cam in self.config.camera_names:
            feats[cam] = (self.config.camera_height, self.config.camera_width, 3)
        return feats

    @property
    def action_features(self) -> dict:
        return {f"{m}.pos": float for m in [*self.config.motors, *self.config.extra_action_motors]}

    # ---- lifecycle ------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self.connect_calls += 1
        self._connected = True
        self._ever_connected = True
        if calibrate and not self.is_calibrated:
            self.calibrate()
        self.configure()

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def disconnect(self) -> None:
        self.disconnect_calls += 1
        self._connected = False

    def _check(self) -> bool:
        """False after a disconnect (RobotClient.stop disconnects while its control loop
        may still be finishing a tick: tolerated and counted, not raised)."""
        if not self._ever_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if not self._connected:
            self.calls_after_disconnect += 1
            return False
        return True

    # ---- I/O ------------------------------------------------------------------------
    def _image(self, cam: str, t: float, state: np.ndarray) -> np.ndarray:
        yy, xx = self._grid
        phase, freq = self._cam_params[cam]
        shift = t * self.config.image_drift_per_obs + float(state.sum()) * self.config.image_drift_per_state
        img = np.empty((*yy.shape, 3), dtype=np.uint8)
        for c in range(3):
            v = phase[c] + freq[c, 0] * yy + freq[c, 1] * xx + shift * (c + 1)
            # A triangle wave: smooth, deterministic, covers 0..255.
            v = np.abs(np.mod(v, 510.0) - 255.0)
            img[..., c] = v.astype(np.uint8)
        return img

    def get_observation(self) -> dict[str, Any]:
        self._check()
        with self._lock:
            state = self.state.copy()
            t = self.observations_taken
            self.observations_taken += 1
        as_value = {"float": float, "float32": np.float32, "float64": np.float64}[self.config.state_value_type]
        obs: dict[str, Any] = {k: as_value(v) for k, v in zip(self._state_keys, state)}
        for cam in self.config.camera_names:
            obs[cam] = self._image(cam, t, state)
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        live = self._check()
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise KeyError(f"action lacks {missing}")
        values = {k: float(action[k]) for k in self.action_features}
        if not live:
            return values
        cfg = self.config
        with self._lock:
            delta = np.array([values[k] for k in self._state_keys]) * cfg.action_gain
            s = self.state + delta
            lim = cfg.state_limit
            if cfg.bound_mode == "clip":
                s = np.clip(s, -lim, lim)
            else:
                s = np.mod(s + lim, 2 * lim) - lim
            self.state = s
            self.executed.append(
                ExecutedAction(len(self.executed), time.time(), values, [float(x) for x in s])
            )
        return values

    # ---- for tests ------------------------------------------------------------------
    def executed_count(self) -> int:
        with self._lock:
            return len(self.executed)

    def executed_snapshot(self) -> list[ExecutedAction]:
        with self._lock:
            return list(self.executed)


def config_for_policy(policy_dir: str | Path, camera_hw: tuple[int, int] | None = None, **overrides) -> VlaDoubleConfig:
    """A double matching a LeRobot policy directory's config.json: its cameras
    (`observation.images.<name>`, at the policy's resolution unless `camera_hw`), its
    state size (motors `joint_0..`) and its action size (extra action motors
    `extra_0..` when the action is longer than the state)."""
    cfg = json.loads((Path(policy_dir) / "config.json").read_text())
    feats = cfg["input_features"]
    cams = [k.removeprefix("observation.images.") for k, v in feats.items() if v["type"] == "VISUAL"]
    shapes = [feats[f"observation.images.{c}"]["shape"] for c in cams]
    state_dim = feats.get("observation.state", {"shape": [0]})["shape"][0]
    action_dim = cfg["output_features"]["action"]["shape"][0]
    if camera_hw is None:
        camera_hw = (shapes[0][1], shapes[0][2]) if shapes else (64, 64)
    motors = [f"joint_{i}" for i in range(state_dim)]
    extra = [f"extra_{i}" for i in range(max(0, action_dim - state_dim))]
    if action_dim < state_dim:
        raise ValueError(f"action ({action_dim}) shorter than the state ({state_dim}): not supported by the double")
    kw = dict(camera_names=cams, camera_height=camera_hw[0], camera_width=camera_hw[1], motors=motors,
              extra_action_motors=extra)
    kw.update(overrides)
    return VlaDoubleConfig(**kw)
