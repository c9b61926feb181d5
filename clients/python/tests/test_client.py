"""PolicyClient against a running server."""

import numpy as np
import pytest

import vla_serve
from vla_serve import PolicyClient


def frame(seed: int, size: int = 32) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (size, size, 3), dtype=np.uint8)


def test_metadata_and_alternating_chunks(server):
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        m = c.metadata()
        assert (m.model, m.action_horizon, m.action_dim, m.action_steps) == ("tiny", 10, 8, 10)
        assert (m.dtype, m.device) == ("f32", "cpu")
        assert m.cameras == ["base_0_rgb", "left_wrist_0_rgb"]
        assert m.sampler == "two-step" and m.reuse_enabled and m.refresh_every == 2
        # The server's float32 rho reads as it was given, not widened.
        assert m.reuse_rho == 0.4 and "reuse_rho=0.4," in repr(m)
        img = frame(1)
        results = [c.act({"base_0_rgb": img, "left_wrist_0_rgb": img}, [0.1, 0.2], "stack", seed=3) for _ in range(4)]
        assert [r.reuse_kind for r in results] == ["full", "reuse", "full", "reuse"]
        assert [r.chunk_index for r in results] == [0, 1, 2, 3]
        r = results[0]
        assert r.actions.shape == (10, 8) and r.actions.dtype == np.float32
        assert r.full_reason == "cold" and r.timings["total"] > 0
        assert 0 < results[1].tokens_recomputed < results[1].tokens_total
        # One robot at a time: every Act ran alone, and its batch was not held open.
        assert all(x.batch["size"] == 1 and 0 <= x.batch["wait_ms"] < 1000 for x in results)

        # Another session fed the same frames starts full, with the same actions.
        other = c.act({"base_0_rgb": img, "left_wrist_0_rgb": img}, [0.1, 0.2], "stack", session="other", seed=3)
        assert other.reuse_kind == "full"
        np.testing.assert_array_equal(other.actions, r.actions)

        # CHW and float images are the same picture.
        chw = c.act({"base_0_rgb": np.transpose(img, (2, 0, 1))}, session="chw", seed=1)
        flt = c.act({"base_0_rgb": (img.astype(np.float32) + 0.5) / 255.0}, session="flt", seed=1)
        np.testing.assert_array_equal(chw.actions, flt.actions)

        # Per-request overrides.
        off = c.act({"base_0_rgb": img, "left_wrist_0_rgb": img}, [0.1], "stack", reuse=False, sampler="euler-3")
        assert (off.reuse_kind, off.full_reason) == ("full", "reuse_disabled")
        with pytest.raises(vla_serve.InvalidArgument, match="reuse.rho"):
            c.act({"base_0_rgb": img}, reuse=1.5)

        c.close_session()
        with pytest.raises(vla_serve.NotFound):
            c.close_session()


def test_prefix_reuse_per_request(server):
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        assert c.metadata().llm_reuse is False
        img = frame(7)
        images = {"base_0_rgb": img, "left_wrist_0_rgb": img}
        full = c.act(images, [0.1], "stack", session="llm", seed=1, llm_reuse=True)
        assert full.prefix_tokens_recomputed == full.prefix_tokens_total > full.tokens_total
        reuse = c.act(images, [0.1], "stack", session="llm", seed=1, llm_reuse=True)
        assert reuse.reuse_kind == "reuse"
        # The ViT's recomputed image tokens plus every language token.
        lang = reuse.prefix_tokens_total - reuse.tokens_total
        assert reuse.prefix_tokens_recomputed == reuse.tokens_recomputed + lang
        # Prefix reuse comes with the drift rule, though the server's own default chunks
        # (ViT reuse alone) check none.
        assert (c.metadata().drift_metric, c.metadata().drift_threshold) == ("", 0.0)
        periodic = c.act(images, [0.1], "stack", session="llm", seed=1, llm_reuse=True)
        assert periodic.full_reason == "periodic"
        cut = {k: frame(99) for k in images}
        drifted = c.act(cut, [0.1], "stack", session="llm", seed=1, llm_reuse=True)
        assert drifted.full_reason == "drift"


def test_errors_carry_the_servers_message(server):
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        with pytest.raises(vla_serve.InvalidArgument, match="images.top"):
            c.act({"top": frame(1)})
        with pytest.raises(vla_serve.InvalidArgument, match="state"):
            c.act({"base_0_rgb": frame(1)}, state=[0.0] * 9)
        with pytest.raises(vla_serve.InvalidArgument, match="state"):
            c.act({"base_0_rgb": frame(1)}, state=[float("nan")])
        with pytest.raises(ValueError, match="3 colour channels"):
            c.act({"base_0_rgb": np.zeros((4, 4, 4), np.uint8)})
        assert c.act({"base_0_rgb": frame(2)}).chunk_index == 0
    assert server.alive()


def test_infer_takes_openpi_observations(server):
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        obs = {
            "observation/image": frame(4, 224),
            "observation/wrist_image": frame(5, 224),
            "observation/state": np.zeros(8),
            "prompt": "put the bowl on the plate",
        }
        first = c.infer(obs)
        assert first["actions"].shape == (10, 7) and first["actions"].dtype == np.float32
        assert set(first) >= {"actions", "policy_timing", "server_timing"}
        assert first["policy_timing"]["infer_ms"] > 0
        assert c.infer(obs)["reuse"]["kind"] == "reuse"
        aloha = {"images": {"cam_high": np.zeros((3, 48, 48), np.uint8)}, "state": np.zeros(8), "prompt": "fold"}
        assert c.infer(aloha)["actions"].shape == (10, 8)
        with pytest.raises(ValueError, match="no recognised camera"):
            c.infer({"observation/front": frame(1)})


def test_api_key(keyed_server):
    s = keyed_server
    with PolicyClient(s.grpc_host, s.grpc_port) as c:
        with pytest.raises(vla_serve.Unauthenticated):
            c.metadata()
    with PolicyClient(s.grpc_host, s.grpc_port, api_key="wrong") as c:
        with pytest.raises(vla_serve.Unauthenticated):
            c.act({"base_0_rgb": frame(1)})
    with PolicyClient(s.grpc_host, s.grpc_port, api_key="s3cret") as c:
        assert c.metadata().model == "tiny"


def test_a_given_noise_decides_the_chunk(server):
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        m = c.metadata()
        assert m.noise_shape == (10, 8)
        noise = np.random.default_rng(0).standard_normal(m.noise_shape).astype(np.float32)
        img = frame(3)
        images = {"base_0_rgb": img, "left_wrist_0_rgb": img}
        # The noise, not the seed, decides the chunk: (H, D) or flat alike.
        a = c.act(images, [0.1], "stack", session="n1", seed=1, noise=noise)
        b = c.act(images, [0.1], "stack", session="n2", seed=2, noise=noise.ravel().tolist())
        np.testing.assert_array_equal(a.actions, b.actions)
        other = c.act(images, [0.1], "stack", session="n3", seed=1, noise=-noise)
        assert not np.array_equal(other.actions, a.actions)
        # Rows and columns swapped: the client knows the shape and says so.
        with pytest.raises(ValueError, match=r"noise: expected shape \(10, 8\)"):
            c.act(images, noise=noise.T)
        with pytest.raises(vla_serve.InvalidArgument, match="noise: expected 10 x 8 = 80 values"):
            c.act(images, noise=noise.ravel()[:79])
        bad = noise.copy()
        bad[1, 2] = np.inf
        with pytest.raises(vla_serve.InvalidArgument, match=r"noise: value 10 \(row 1, column 2\) is inf"):
            c.act(images, noise=bad)
        assert c.act(images, [0.1], "stack", session="n1", noise=noise).chunk_index == 1

    # infer() takes the openpi observation dict's `noise`, as the websocket does.
    obs = {
        "observation/image": frame(4, 224),
        "observation/wrist_image": frame(5, 224),
        "observation/state": np.zeros(8),
        "prompt": "put the bowl on the plate",
        "noise": noise,
    }
    chunks = []
    for _ in range(2):
        with PolicyClient(server.grpc_host, server.grpc_port) as c:
            chunks.append(c.infer(obs)["actions"])
    np.testing.assert_array_equal(chunks[0], chunks[1])


def test_warm_start_from_the_sessions_last_chunk(server):
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        img = frame(7)
        images = {"base_0_rgb": img, "left_wrist_0_rgb": img}
        first = c.act(images, [0.1], "stack", session="w", sampler="warm-1", seed=1, executed=0)
        assert first.warm == {"warm": False, "cold_reason": "no_previous_chunk", "executed": 0,
                              "start_time": 1.0, "evaluations": 2}
        second = c.act(images, [0.1], "stack", session="w", sampler="warm-2", seed=2, executed=3)
        assert second.warm["warm"] and second.warm["cold_reason"] == ""
        assert (second.warm["executed"], second.warm["evaluations"]) == (3, 2)
        assert c.act(images, [0.1], "stack", session="w", seed=3).warm is None
        with pytest.raises(vla_serve.InvalidArgument, match="executed"):
            c.act(images, [0.1], "stack", session="w", sampler="warm-1")
        with pytest.raises(ValueError, match="warm-N"):
            c.act(images, sampler="warm")
