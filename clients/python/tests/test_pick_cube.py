"""The pick-cube task: deterministic episodes, a scripted expert that succeeds, a success
check that names the instructed cube, and the evaluation's statistics."""

import numpy as np
import pytest

from vla_serve.eval import percentile, wilson
from vla_serve.tasks.pick_cube import CAMERAS, COLOURS, PickCube


@pytest.fixture(scope="module")
def env():
    e = PickCube(64)
    yield e
    e.close()


def run_expert(env, seed, target=None):
    env.reset(seed)
    named = env.target
    if target is not None:
        env.target = target  # the expert goes for this cube ...
    while env.steps < env.max_steps:
        env.step(env.expert_action(), observe=False)
        if env.success():
            break
    env.target = named  # ... and success is judged for the instructed one
    return env.success()


def test_an_episode_is_its_seed(env):
    a = env.reset(7)
    cubes = {c: env.cube_pos(c) for c in COLOURS}
    b = env.reset(7)
    assert a["prompt"] == b["prompt"]
    assert all(np.array_equal(a["images"][c], b["images"][c]) for c in CAMERAS)
    assert all(np.allclose(env.cube_pos(c), cubes[c]) for c in COLOURS)
    other = env.reset(8)
    assert not np.array_equal(other["images"]["scene"], a["images"]["scene"])
    assert a["images"]["scene"].shape == (64, 64, 3) and a["state"].shape == (4,)
    # Every instruction comes up over a few seeds.
    prompts = {env.reset(s)["prompt"] for s in range(30)}
    assert prompts == {f"pick up the {c} cube" for c in COLOURS}


def test_the_expert_succeeds_and_the_wrong_cube_fails(env):
    assert sum(run_expert(env, s) for s in range(10)) >= 9
    assert env.outcome() == "success"
    wrong = 0
    for s in range(6):
        env.reset(s)
        other = next(c for c in COLOURS if c != env.target)
        wrong += run_expert(env, s, target=other)
        # The fingers first closed on the other cube, and the episode says so.
        assert env.outcome() == "wrong cube"
    assert wrong == 0
    env.reset(0)
    for _ in range(3):
        env.step([0.0, 0.0, 0.0, 0.0], observe=False)
    assert env.outcome() == "never closed"
    env.step([0.0, 0.0, 0.0, 1.0], observe=False)  # closed in the air, far from any cube ...
    assert env.outcome() in ("missed", "wrong cube")  # ... so the first grasp names the nearest


def test_actions_are_checked(env):
    env.reset(0)
    with pytest.raises(ValueError, match="4 finite numbers"):
        env.step([0.0, 0.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match="4 finite numbers"):
        env.step([0.0, 0.0])


def test_wilson_interval_and_percentile():
    lo, hi = wilson(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3
    lo, hi = wilson(200, 200)
    assert abs(hi - 1.0) < 1e-9 and abs(lo - 0.9812) < 1e-3
    assert percentile([5.0, 1.0, 3.0, 2.0, 4.0], 0.95) == 5.0
    assert percentile(list(map(float, range(1, 101))), 0.95) == 95.0


def test_the_evaluation_makes_the_task_at_its_own_size_and_step_limit():
    from argparse import Namespace

    from vla_serve.eval import make_task

    task = make_task(Namespace(task="pick-cube", image_size=None, max_steps=None))
    try:
        assert (task.image_size, task.max_steps) == (64, 60)
    finally:
        task.close()
    task = make_task(Namespace(task="pick-cube", image_size=32, max_steps=3))
    try:
        task.reset(0)
        for _ in range(3):
            assert not task.done
            task.step(np.zeros(4), observe=False)
        assert task.done and not task.success()
        assert task.observation()["images"][CAMERAS[0]].shape == (32, 32, 3)
    finally:
        task.close()
