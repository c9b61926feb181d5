"""The shipped demo policy in closed loop on the pick-cube task, served three ways: 10 steps
without reuse (row a of docs/demo-policy.md's table), the paper's configuration (row d:
two-step with the directory's adaptor, ViT token reuse at rho 0.4, a full chunk every 2)
and row f (d with prefix-LLM reuse and a full chunk every 4, as `--llm-reuse` comes: with
its drift rule).

What this checks is the loop a user runs first, end to end: the demo directory loads
through the LeRobot path with its tokenizer and adaptor, the evaluation maps the task's
cameras onto the model's, every episode runs to its end with finite actions that move the
gripper, every instruction comes up, rows d and f compute reuse chunks while row a does
none, row f's drift rule refreshes some of its planned reuse chunks, and every row picks
up the instructed cube at least as often as SUCCESS_FLOOR, a floor set well below the
rates docs/demo-policy.md's table measures over 600 episodes (so a broken loader, camera
mapping, sampler or reuse path fails it, and episode-to-episode luck does not).

Row w2 is the warm-start sampler (2 Euler steps from each session's last chunk, shifted by
the actions the evaluation says it executed, from t = 0.7; no reuse): its chunks after an
episode's first start warm, and it succeeds about as often as two-step.

The SmolVLA demo (`demo-smolvla`, trained on the same demonstrations) runs rows a and d
the same way: its VLM's config, tokenizer and adaptor come from its directory, its
prefix ends in the state token and its expert cross-attends the VLM's keys and values."""

import json

import numpy as np
import pytest

from server import Server
from vla_serve import eval as evaluation

EPISODES = 20
# Row a measured 96.8 %, row d 92.7 % and row f 92.2 % over 600 episodes
# (docs/demo-policy.md); at these floors, 20 episodes of a row that succeeds as often as
# measured fall short with a chance of 2e-6 (a), 5e-6 (d) and 8e-6 (f). The seeds are
# fixed, so a run only changes with the kernels' rounding (another instruction set), not
# from one run to the next.
# The SmolVLA demo measured 66.8 % (a) and 63.2 % (d) over 600 episodes
# (docs/demo-smolvla.md: it confuses the blue cube and the green one); at 0.3, 20 episodes
# at those rates fall short with a chance of 2e-4 and 6e-4, while a broken loader or
# camera mapping picks up nothing. (On seeds 1000-1019 the debug build gave 17 and 14.)
SUCCESS_FLOOR = {("demo", "a"): 0.7, ("demo", "d"): 0.6, ("demo", "f"): 0.6, ("demo", "w2"): 0.6,
                 ("demo-smolvla", "a"): 0.3, ("demo-smolvla", "d"): 0.3}

ROWS = {
    "a": ["--sampler", "euler-10", "--no-reuse", "--no-adaptor"],
    "d": ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "2"],
    "f": ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse"],
    "w2": ["--sampler", "warm-2", "--warm-start-time", "0.7", "--no-reuse"],
}


@pytest.mark.parametrize(("model", "row"), sorted(SUCCESS_FLOOR))
def test_the_demo_policy_runs_closed_loop(model, row, tmp_path):
    server = Server(*ROWS[row], model=model)
    out = tmp_path / "eval.json"
    try:
        policy = evaluation.GrpcPolicy(server.grpc_host, server.grpc_port, None, None)
        meta = policy.meta
        assert meta.cameras == ["observation.images.scene", "observation.images.wrist"]
        assert (meta.state_dim, meta.action_dim, meta.action_horizon) == (4, 4, 10)
        assert meta.adaptor_fitted == (row != "a")
        assert evaluation.main(["--host", server.grpc_host, "--port", str(server.grpc_port), "--episodes",
                                str(EPISODES), "--first-seed", "1000", "--replan", "2", "--quiet",
                                "--json", str(out)]) == 0
        # One more chunk, to look at the actions themselves.
        from vla_serve.tasks.pick_cube import PickCube

        task = PickCube()
        obs = task.reset(1000)
        chunk = policy.act(obs, "look", None, 1, policy.cameras(list(task.cameras)))["actions"]
        task.close()
    finally:
        assert server.stop() == 0, "".join(server.log)
    assert chunk.shape == (10, 4) and np.all(np.isfinite(chunk))
    # Moves of a few centimetres at most and a grip command in [0, 1], in robot units.
    assert np.all(np.abs(chunk[:, :3]) < 0.08) and np.abs(chunk[:, :3]).max() > 1e-4, chunk
    assert np.all((chunk[:, 3] > -0.3) & (chunk[:, 3] < 1.3)), chunk
    result = json.loads(out.read_text())
    summary = result["summary"]
    assert summary["episodes"] == EPISODES and len(result["episodes"]) == EPISODES
    assert all(e["steps"] >= 1 and len(e["acts"]) >= 1 for e in result["episodes"])
    assert len(summary["by_prompt"]) == 3, summary["by_prompt"]
    assert summary["act_ms_median"] > 0
    assert summary["success_rate"] >= SUCCESS_FLOOR[model, row], summary
    if row in ("a", "w2"):
        assert summary["reuse_share"] == 0.0, summary
    else:
        assert summary["reuse_share"] > 0.2, summary
    # Only prefix reuse comes with the drift rule.
    if row == "f":
        assert summary["drift_share"] > 0.02, summary
    else:
        assert summary["drift_share"] == 0.0, summary
    # Each episode's first chunk is cold; the rest continue the last one.
    if row == "w2":
        assert summary["warm_share"] > 0.8, summary
        assert summary["warm_cold_reasons"] == {"no_previous_chunk": EPISODES}, summary
    else:
        assert summary["warm_share"] is None, summary


def test_episodes_end_the_same_when_eight_robots_run_at_once(tmp_path):
    """The paper's configuration (row d: reuse chunks, which run on their own inside a
    batch, and two-step full chunks, which share its passes) with 8 robots at once: the
    server batches their Acts, and the episodes end as they do with one robot at a time.
    Each chunk is its unbatched twin to within 1e-5 (the model tests check that), not bit
    for bit, and which requests share a batch depends on timing, so a contact-rich episode
    can end otherwise: over seeds 0-199, 3 of 200 episodes of row d (and 1 of row a) did,
    185 successes against 184 (docs/performance.md). A broken batch path fails most."""
    server = Server(*ROWS["d"], "--batch-wait-ms", "2", model="demo")
    runs = {}
    try:
        for robots in (1, 8):
            out = tmp_path / f"robots-{robots}.json"
            assert evaluation.main(["--host", server.grpc_host, "--port", str(server.grpc_port), "--episodes",
                                    "16", "--first-seed", "2000", "--replan", "2", "--quiet", "--robots",
                                    str(robots), "--json", str(out)]) == 0
            runs[robots] = json.loads(out.read_text())
    finally:
        assert server.stop() == 0, "".join(server.log)
    alone, together = runs[1], runs[8]
    assert alone["summary"]["mean_batch_size"] == 1.0
    assert together["summary"]["mean_batch_size"] > 1.5, together["summary"]
    assert together["summary"]["robots"] == 8
    assert [e["seed"] for e in together["episodes"]] == [e["seed"] for e in alone["episodes"]]
    flips = sum(a["success"] != b["success"] for a, b in zip(alone["episodes"], together["episodes"]))
    assert flips <= 2, (flips, alone["summary"], together["summary"])
    assert abs(together["summary"]["successes"] - alone["summary"]["successes"]) <= 2
