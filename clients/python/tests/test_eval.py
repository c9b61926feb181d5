"""The evaluation loop against a scripted policy and task: which actions run, what each
Act is told about real-time chunking, and what the summary counts."""

import argparse
import math

import numpy as np
import pytest

from vla_serve import eval as evaluation


class Task:
    """Counts steps; each action is recorded; succeeds after `succeed_at` steps."""

    cameras = ("scene",)
    action_names = ("a",)
    control_hz = 10

    def __init__(self, succeed_at=None, max_steps=23):
        self.succeed_at, self.max_steps = succeed_at, max_steps
        self.executed, self.observed = [], []

    def reset(self, seed):
        self.steps, self.prompt = 0, f"task {seed % 2}"
        return self.observation()

    def observation(self):
        self.observed.append(self.steps)
        return {"images": {"scene": np.zeros((4, 4, 3), np.uint8)}, "state": np.zeros(1), "prompt": self.prompt}

    def step(self, action, observe=True):
        self.executed.append(float(action[0]))
        self.steps += 1
        return self.observation() if observe else None

    def success(self):
        return self.succeed_at is not None and self.steps >= self.succeed_at

    @property
    def done(self):
        return self.success() or self.steps >= self.max_steps

    def close(self):
        pass


class Policy:
    """Chunk k holds 100 k + i at index i; records each Act's rtc facts."""

    def __init__(self, warm=False):
        self.requests = []
        self.executed = []
        self.warm = warm

    def new_session(self):
        return "s"

    def end_session(self, session):
        pass

    def act(self, obs, session, rtc, seed, mapping, executed=0):
        k = len(self.requests)
        self.requests.append((rtc, seed))
        self.executed.append(executed)
        return {"warm": None if not self.warm else {"warm": k > 0, "cold_reason": "" if k else "no_previous_chunk"},"actions": (100.0 * k + np.arange(10.0))[:, None], "round_trip_ms": 1.0, "server_ms": 2.0 + k,
                "reuse": k % 2 == 1, "full_reason": None if k % 2 else ("cold" if k == 0 else "drift"),
                "rtc": None if rtc is None else {"status": "guided", "boundary_jump": 0.5}}

    def baseline(self, obs, session, seed, mapping):
        return np.zeros((10, 1))


def args(**kw):
    base = dict(replan=5, rtc=False, delay=2, no_guidance=False, baseline=False, task="pick-cube", first_seed=0)
    return argparse.Namespace(**{**base, **kw})


def test_synchronous_chunks_run_their_first_replan_actions():
    task, policy = Task(), Policy()
    e = evaluation.run_episode(task, policy, 3, args(), {"scene": "scene"}, None)
    assert task.executed[:7] == [0, 1, 2, 3, 4, 100, 101]
    assert len(policy.requests) == 5 and all(r is None for r, _ in policy.requests)
    # Cameras render for the observations that are sent, not for every step.
    assert task.observed == [0, 5, 10, 15, 20]
    # The noise seeds depend on the episode and the chunk only.
    assert [s for _, s in policy.requests] == [evaluation.act_seed(3, k) for k in range(5)]
    assert not e["success"] and e["steps"] == 23


def test_every_act_says_how_much_of_the_last_chunk_was_executed():
    task, policy = Task(), Policy()
    evaluation.run_episode(task, policy, 3, args(), {"scene": "scene"}, None)
    assert policy.executed == [0, 5, 5, 5, 5]
    task, policy = Task(), Policy()
    evaluation.run_episode(task, policy, 0, args(rtc=True), {"scene": "scene"}, None)
    assert policy.executed[:2] == [0, 5]


def test_the_summary_gives_the_share_of_warm_started_chunks():
    a = args()
    episodes = [evaluation.run_episode(Task(), Policy(warm=True), s, a, {"scene": "scene"}, None) for s in range(2)]
    s = evaluation.summarise(episodes, a)
    # Each episode's first chunk is cold, its four others warm.
    assert s["warm_share"] == 8 / 10
    assert s["warm_cold_reasons"] == {"no_previous_chunk": 2}
    assert "warm-started from the last one: 80.0 % (cold: no_previous_chunk 2)" in evaluation.report(s)
    plain = evaluation.summarise([evaluation.run_episode(Task(), Policy(), 0, a, {"scene": "scene"}, None)], a)
    assert plain["warm_share"] is None and "warm-started" not in evaluation.report(plain)


def test_asynchronous_chunks_take_over_after_the_delay():
    task, policy = Task(), Policy()
    evaluation.run_episode(task, policy, 0, args(rtc=True), {"scene": "scene"}, None)
    # Five of the first chunk, two more while the call runs, then the new chunk from index 2.
    assert task.executed[:10] == [0, 1, 2, 3, 4, 5, 6, 102, 103, 104]
    assert policy.requests[0][0] == {"guidance": True}
    assert policy.requests[1][0] == {"executed": 5, "delay": 2, "guidance": True}
    # The observation sent is the one taken at the fifth action, not after the delay.
    assert task.observed[:2] == [0, 5]


def test_a_delay_as_long_as_the_replan_period_sends_fresh_observations():
    task, policy = Task(), Policy()
    evaluation.run_episode(task, policy, 0, args(rtc=True, replan=2, delay=2), {"scene": "scene"}, None)
    # Two actions, two more during the call, and the next Act at once from the new
    # chunk's index 2: each Act sees the scene as it is when it is sent.
    assert task.executed[:8] == [0, 1, 2, 3, 102, 103, 202, 203]
    assert policy.requests[1][0] == {"executed": 2, "delay": 2, "guidance": True}
    assert policy.requests[2][0] == {"executed": 2, "delay": 2, "guidance": True}
    sent = [0, 2, 4, 6]
    assert all(step in task.observed for step in sent), task.observed


def test_the_summary_counts_successes_latency_reuse_and_prompts():
    a = args(baseline=True)
    episodes = [evaluation.run_episode(Task(succeed_at=n), Policy(), s, a, {"scene": "scene"}, None)
                for s, n in enumerate([3, None, 8, 12])]
    s = evaluation.summarise(episodes, a)
    assert (s["episodes"], s["successes"]) == (4, 3)
    lo, hi = s["wilson95"]
    assert lo < 0.75 < hi
    assert s["by_prompt"] == {"task 0": {"episodes": 2, "successes": 2}, "task 1": {"episodes": 2, "successes": 1}}
    acts = [a for e in episodes for a in e["acts"]]
    assert s["acts"] == len(acts) == 1 + 5 + 2 + 3
    assert s["reuse_share"] == sum(a["reuse"] for a in acts) / len(acts)
    # Full chunks after an episode's first are the drift rule's here: chunks 2 and 4 of the
    # second episode, chunk 2 of the fourth.
    assert sum(a["drift_refresh"] for a in acts) == 3
    assert s["drift_share"] == 3 / len(acts)
    assert "run in full by the drift rule: 27.3 %" in evaluation.report(s)
    # Chunk k of every episode is 100 k + i against a zero baseline.
    assert s["error_to_baseline_mean"] > 0
    assert "3/4 succeeded" in evaluation.report(s)



def test_the_paired_difference_is_signed_bounded_and_narrower_than_unpaired():
    # 600 episodes, as a row of the demo's table: 560 succeed in both rows, 21 only in the
    # first, 9 only in the second, 10 in neither.
    first = [True] * 581 + [False] * 19
    second = [True] * 560 + [False] * 21 + [True] * 9 + [False] * 10
    diff, lo, hi = evaluation.paired_difference(first, second)
    assert math.isclose(diff, (581 - 569) / 600)
    assert 0.0 < lo < diff < hi, (lo, hi)  # 21 against 9 discordant pairs
    # Swapped rows give the mirrored interval.
    back = evaluation.paired_difference(second, first)
    assert math.isclose(back[0], -diff) and math.isclose(back[1], -hi) and math.isclose(back[2], -lo)
    # The same two rates over unpaired episodes (Newcombe's unpaired hybrid interval, the
    # correlation taken as 0) reach below 0: pairing is what shows the difference.
    l1, _ = evaluation.wilson(581, 600)
    _, u2 = evaluation.wilson(569, 600)
    unpaired_lower = diff - math.sqrt((581 / 600 - l1) ** 2 + (u2 - 569 / 600) ** 2)
    assert unpaired_lower < 0.0 < lo, (unpaired_lower, lo)
    # Equal rows: no difference, a narrow interval around 0.
    same = evaluation.paired_difference(second, second)
    assert same[0] == 0.0 and -0.01 < same[1] < 0.0 < same[2] < 0.01
    # Every pair discordant, and margins of 0 and n: still inside [-1, 1].
    _, lo_all, hi_all = evaluation.paired_difference([True] * 5, [False] * 5)
    assert 0.0 < lo_all < 1.0 == hi_all
    with pytest.raises(ValueError, match="same episodes"):
        evaluation.paired_difference([True], [True, False])


def test_every_option_has_help_and_shows_its_default(capsys):
    with pytest.raises(SystemExit) as e:
        evaluation.main(["--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    ap = evaluation.parser()
    options = [a for a in ap._actions if a.option_strings and a.dest != "help"]
    assert len(options) >= 20
    for action in options:
        assert action.help and len(action.help) > 10, action.option_strings
        name = action.option_strings[0]
        # The option is listed with its own help text (argparse's metavar after it).
        shown = ap._get_formatter()._format_action_invocation(action)
        assert f"{shown} {action.help.split('%')[0].split()[0]}" in text, name
        if action.default is not None and action.default is not False:
            assert f"(default: {action.default})" in text, name
    # Off by default, or the task's own: no "(default: None)" or "(default: False)".
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "--first-seed FIRST_SEED the seed of the first episode" in text and "(default: 0)" in text
