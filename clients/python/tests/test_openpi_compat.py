"""The unmodified openpi-client package from PyPI against vla-serve's websocket."""

import re

import numpy as np
import pytest

from openpi_client import websocket_client_policy


def reuse_chunks(server) -> float:
    m = re.search(r'^vla_chunks_total\{kind="reuse",reason="none"\} (\S+)$', server.metrics(), re.M)
    assert m, "vla_chunks_total{kind=reuse} missing from /metrics"
    return float(m.group(1))


def libero_observation(rng) -> dict:
    # As openpi's LIBERO example sends it: 224 x 224 HWC uint8, 8-D state.
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8),
        "prompt": "put the black bowl on the plate",
    }


def test_websocket_client_policy_runs_a_libero_loop(server):
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.http_port)
    meta = policy.get_server_metadata()
    assert meta["model"] == "tiny"
    rng = np.random.default_rng(0)
    reuse_before = reuse_chunks(server)
    results = [policy.infer(libero_observation(rng)) for _ in range(3)]
    for r in results:
        assert r["actions"].shape == (10, 7)
        assert r["actions"].dtype == np.float32
        assert r["policy_timing"]["infer_ms"] > 0
        assert r["server_timing"]["infer_ms"] > 0
    assert "prev_total_ms" not in results[0]["server_timing"]
    assert results[1]["server_timing"]["prev_total_ms"] > 0
    # The connection's second chunk reused its cache, and /metrics saw it.
    assert results[1]["reuse"]["kind"] == "reuse"
    assert reuse_chunks(server) > reuse_before


def test_a_bad_observation_raises_the_clients_error_and_the_server_keeps_serving(server):
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.http_port)
    bad = {"observation/image": np.zeros((224, 224, 4), np.uint8), "prompt": "x"}
    with pytest.raises(RuntimeError, match="observation/image"):
        policy.infer(bad)
    assert server.alive()
    again = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.http_port)
    assert again.infer(libero_observation(np.random.default_rng(1)))["actions"].shape == (10, 7)


def test_an_observations_noise_decides_the_chunk(server):
    """openpi-client sends a numpy `noise` in the observation dict as any other array:
    the same noise gives the same chunk on two connections, and the gRPC client's."""
    from vla_serve import PolicyClient

    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.http_port)
    assert list(policy.get_server_metadata()["noise_shape"]) == [10, 8]
    obs = libero_observation(np.random.default_rng(2))
    obs["noise"] = np.random.default_rng(3).standard_normal((10, 8)).astype(np.float32)
    first = policy.infer(obs)["actions"]
    again = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.http_port)
    np.testing.assert_array_equal(again.infer(obs)["actions"], first)
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        np.testing.assert_array_equal(c.infer(obs)["actions"], first)
    # Shaped by LIBERO's 7 action dims instead of the model's 8: refused, naming it.
    obs["noise"] = obs["noise"][:, :7]
    bad = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.http_port)
    with pytest.raises(RuntimeError, match="noise: expected 10 x 8 = 80 values"):
        bad.infer(obs)
    assert server.alive()
