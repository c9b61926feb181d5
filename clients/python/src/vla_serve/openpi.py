"""openpi's observation layouts (LIBERO, DROID, ALOHA) mapped to the model's cameras,
as the server maps them on its websocket."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

# (camera keys -> model camera slot, state keys, embodiment action dim). Slots are the
# model's cameras in order (pi0: base, left wrist, right wrist).
LAYOUTS = {
    "LIBERO": (
        {"observation/image": 0, "observation/wrist_image": 1},
        ["observation/state"],
        7,
    ),
    "DROID": (
        {"observation/exterior_image_1_left": 0, "observation/wrist_image_left": 1},
        ["observation/joint_position", "observation/gripper_position"],
        8,
    ),
    "ALOHA": (
        {"images/cam_high": 0, "images/cam_left_wrist": 1, "images/cam_right_wrist": 2},
        ["state"],
        14,
    ),
}


def flatten(obs: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts (ALOHA's ``images``) become ``a/b`` keys."""
    out: dict[str, Any] = {}
    for k, v in obs.items():
        key = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def observation_to_request(obs: Mapping[str, Any], cameras: list[str], model_action_dim: int):
    """(images by model camera, state, prompt, action dim to keep) for an openpi dict."""
    flat = flatten(obs)
    for name, (camera_keys, state_keys, action_dim) in LAYOUTS.items():
        if not any(k in flat for k in camera_keys):
            continue
        images = {
            cameras[slot]: flat[key]
            for key, slot in camera_keys.items()
            if key in flat and slot < len(cameras)
        }
        parts = [np.asarray(flat[k], dtype=np.float64).ravel() for k in state_keys if k in flat]
        state = np.concatenate(parts) if parts else np.zeros(0)
        prompt = flat.get("prompt") or ""
        return images, state, str(prompt), min(action_dim, model_action_dim)
    expected = "; ".join(f"{n}: {', '.join(k)}" for n, (k, _, _) in LAYOUTS.items())
    raise ValueError(f"no recognised camera image in the observation (expected {expected}); got {sorted(flat)}")
