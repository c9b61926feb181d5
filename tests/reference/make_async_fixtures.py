"""Writes the pickles of tests/fixtures/lerobot_async/ that the Rust unit tests of the
LeRobot async-inference service read: what LeRobot 0.6.1's RobotClient sends (its own
dataclasses, pickled by Python under protocols 4 and 5), and hostile pickles that name
other globals. Run in a venv with lerobot==0.6.1:

    .venv-lerobot/bin/python tests/reference/make_async_fixtures.py
"""

import pathlib
import pickle

import numpy as np
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.utils.feature_utils import hw_to_dataset_features

OUT = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_async"


def features():
    hw = {"shoulder.pos": float, "elbow.pos": float, "grip.pos": float,
          "front": (6, 8, 3), "wrist": (4, 4, 3)}
    return hw_to_dataset_features(hw, "observation", use_video=False)


def observation(must_go: bool) -> TimedObservation:
    front = (np.arange(6 * 8 * 3) % 251).astype(np.uint8).reshape(6, 8, 3)
    wrist = np.full((4, 4, 3), 7, np.uint8)
    return TimedObservation(
        timestamp=1700000000.25,
        timestep=41,
        observation={
            "shoulder.pos": 1.5,
            "elbow.pos": np.float32(-2.25),  # a numpy scalar, as some motor buses give
            "grip.pos": np.float64(0.125),
            "front": front,
            "wrist": wrist,
            "task": "pick up the red cube",
        },
        must_go=must_go,
    )


class Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    setup = RemotePolicyConfig("pi0", "user/model", features(), 7, "cpu",
                               {"observation.images.front": "observation.images.scene"})
    files = {
        "setup.pkl": pickle.dumps(setup, protocol=4),
        "observation_p4.pkl": pickle.dumps(observation(True), protocol=4),
        "observation_p5.pkl": pickle.dumps(observation(False), protocol=5),
        # os.system inside the observation dict: must be refused, never run.
        "evil_global.pkl": pickle.dumps(
            TimedObservation(0.0, 0, {"task": Evil()}, False), protocol=4),
        # A plain dict instead of the dataclass.
        "not_dataclass.pkl": pickle.dumps({"timestamp": 0.0, "timestep": 0}, protocol=4),
    }
    for name, data in files.items():
        (OUT / name).write_bytes(data)
        print(name, len(data))


if __name__ == "__main__":
    main()
