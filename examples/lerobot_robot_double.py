"""A robot double for LeRobot 0.6.1's `RobotClient` (lerobot.async_inference.robot_client):
LeRobot's own remote-inference client driving a simulated arm, to try vla-serve's LeRobot
service without a robot.

    vla-serve serve --model demo
    python examples/lerobot_robot_double.py --server localhost:50051 --fps 30 \
        --task "pick up the red cube" --actions 300

It needs LeRobot with its async extra (`pip install "lerobot[async]==0.6.1"`, Python
3.12 or newer) and nothing of a real robot's (no servo SDK, no cameras). The script
builds LeRobot's `RobotClientConfig` and `RobotClient` for this double and runs them as
LeRobot's `robot_client` command does (`start()`: Ready, then the policy setup; the
action receiver and the control loop), until the robot has executed `--actions`
actions or `--seconds` have passed, then prints what it executed. It exits 1 when the
server refuses the setup (LeRobot's client logs the reason and would exit 0) or when
fewer actions than asked ran in time. `--fps` is the robot's control rate: start the
server with the same `--lerobot-fps` (30 by default), which stamps each chunk's
actions 1/fps apart. `--policy-dir DIR` shapes the robot after a LeRobot policy
directory's config.json (its cameras, state and action sizes); by default it has the
demo policy's: cameras `scene` and `wrist` at 64 x 64, four motors. `--help` lists the
rest.

The double is registered as robot type `vla_double` (`RobotConfig.register_subclass`), so
an unmodified `RobotClient` builds it from its config through `make_robot_from_config`,
exactly as it builds a real arm. To use it from Python, import this file as a top-level
module (the LeRobot client tests import it as `robot_double`): LeRobot finds the `Robot`
class of a third-party config by stripping `Config` from the config class's name and
looking in the config's module's parent, which for a top-level module (or this script
run as `__main__`) is the module itself.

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

import argparse
import json
import sys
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


# ---- the command ---------------------------------------------------------------------


def _camera_size(text: str) -> tuple[int, int]:
    h, sep, w = text.partition("x")
    try:
        size = (int(h), int(w))
    except ValueError:
        size = (0, 0)
    if not sep or min(size) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: needs HEIGHTxWIDTH, e.g. 96x128")
    return size


def _positive(kind):
    def parse(text: str):
        value = kind(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{text}: must be positive")
        return value

    return parse


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, unless it has none (None)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        return action.help if action.default is None else super()._get_help_string(action)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python examples/lerobot_robot_double.py",
        description="LeRobot's RobotClient driving a simulated robot against a policy server "
                    "(vla-serve's gRPC port, or LeRobot's own policy_server).",
        formatter_class=_Help,
    )
    ap.add_argument("--server", default="localhost:50051", metavar="HOST:PORT",
                    help="the policy server's gRPC address (LeRobot's --server_address)")
    ap.add_argument("--fps", type=_positive(int), default=30,
                    help="the robot's control rate (actions per second); start vla-serve with the same "
                         "--lerobot-fps")
    ap.add_argument("--task", default="pick up the red cube", help="the instruction sent with each observation")
    ap.add_argument("--policy-type", default="pi0",
                    help="the served model's variant (pi0 or pi05; vla-serve refuses any other)")
    ap.add_argument("--pretrained-name-or-path", default="demo",
                    help="the checkpoint the robot names (vla-serve logs it and serves the model it was started "
                         "with; LeRobot's policy_server loads it)")
    ap.add_argument("--policy-dir", type=Path, default=None, metavar="DIR",
                    help="shape the robot after this LeRobot policy directory's config.json (cameras, state, "
                         "actions); default: the demo policy's shape")
    ap.add_argument("--camera-size", type=_camera_size, default=None, metavar="HxW",
                    help="the cameras' resolution (the server resizes to the policy's); default: the policy's")
    ap.add_argument("--actions-per-chunk", type=_positive(int), default=None,
                    help="actions asked for per chunk (at most the model's horizon is served); default: the "
                         "policy directory's chunk_size, else 50")
    ap.add_argument("--chunk-size-threshold", type=float, default=0.5,
                    help="LeRobot's: the share of a chunk left in the queue when the next observation is sent")
    ap.add_argument("--gain", type=float, default=1.0,
                    help="the double's motion: state += gain x action, per motor")
    ap.add_argument("--actions", type=_positive(int), default=300, help="stop after this many executed actions")
    ap.add_argument("--seconds", type=_positive(float), default=120.0,
                    help="give up after this long (exit status 1 if fewer than --actions ran)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    # Importing LeRobot's client sets up its logging: INFO on the console, and a log
    # file logs/robot_client_<time>.log under the working directory.
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import RobotClient

    shape: dict[str, Any] = {"action_gain": args.gain}
    chunk = args.actions_per_chunk
    if args.policy_dir is not None:
        robot_config = config_for_policy(args.policy_dir, camera_hw=args.camera_size, **shape)
        if chunk is None:
            chunk = int(json.loads((args.policy_dir / "config.json").read_text()).get("chunk_size", 50))
    else:
        if args.camera_size is not None:
            shape["camera_height"], shape["camera_width"] = args.camera_size
        robot_config = VlaDoubleConfig(**shape)
    cfg = RobotClientConfig(
        policy_type=args.policy_type,
        pretrained_name_or_path=args.pretrained_name_or_path,
        robot=robot_config,
        actions_per_chunk=chunk or 50,
        task=args.task,
        server_address=args.server,
        chunk_size_threshold=args.chunk_size_threshold,
        fps=args.fps,
    )
    client = RobotClient(cfg)  # builds and connects the double, opens the channel
    robot: VlaDouble = client.robot
    if not client.start():
        client.stop()
        print(f"error: {args.server} refused the robot's setup or could not be reached (LeRobot's log line above "
              "says why)", file=sys.stderr)
        return 1
    # As LeRobot's robot_client runs them, but the control loop in a thread of its own
    # too, so that this thread can stop both once enough actions ran.
    receiver = threading.Thread(target=client.receive_actions, name="receive_actions", daemon=True)
    loop = threading.Thread(target=client.control_loop, kwargs={"task": args.task}, name="control_loop", daemon=True)
    receiver.start()
    loop.start()
    started = time.monotonic()
    try:
        while robot.executed_count() < args.actions and time.monotonic() - started < args.seconds:
            if not loop.is_alive():
                break
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        # Closing the channel ends the receiver's pending GetActions, which LeRobot's
        # client logs as an error: the stop, not a failure.
        client.stop()
        loop.join(timeout=10)
        receiver.join(timeout=10)
    executed = robot.executed_snapshot()
    elapsed = time.monotonic() - started
    span = executed[-1].wall_time - executed[0].wall_time if executed else 0.0
    rate = (len(executed) - 1) / span if span > 0 else 0.0
    state = ", ".join(f"{m}={v:.4f}" for m, v in zip(robot.config.motors, robot.state))
    print(f"executed {len(executed)} actions in {elapsed:.1f} s ({rate:.1f} actions/s at --fps {args.fps}); "
          f"state {state}")
    if len(executed) < args.actions:
        print(f"error: {len(executed)} of {args.actions} actions ran in {args.seconds:g} s", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
