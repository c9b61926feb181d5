"""`python -m vla_serve.grpc_call`: the README's gRPC calls without grpcurl. Against an
in-process service that records what reached it (the JSON mapping, the key, the ways of
naming a method, errors), then against the server itself with the README's requests, and
over TLS."""

import io
import json
from concurrent import futures

import grpc
import numpy as np
import pytest

from server import Server
# The TLS tests' self-signed certificate and the server that presents it.
from test_tls import cert, tls_server  # noqa: F401
from vla_serve import grpc_call
from vla_serve._proto import policy_pb2 as pb
from vla_serve._proto import policy_pb2_grpc as pb_grpc

BLACK_2X2 = "AAAAAAAAAAAAAAAA"  # the README's black 2 x 2 RGB8 image, base64


class Recorder(pb_grpc.PolicyServiceServicer):
    def __init__(self):
        self.requests, self.metadata = [], []

    def GetMetadata(self, request, context):
        self.metadata.append(dict(context.invocation_metadata()))
        return pb.Metadata(model="recorded", cameras=["observation.images.scene"], action_horizon=2, action_dim=3)

    def Act(self, request, context):
        self.requests.append(request)
        if not request.observation.images:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "observation.images: at least one camera is needed")
        actions = np.arange(6, dtype="<f4") / 4
        return pb.ActResponse(session_id=request.session_id, horizon=2, action_dim=3, actions=actions.tobytes())


def health_check(request: bytes, context) -> bytes:
    # HealthCheckResponse{status: SERVING} when asked about the policy service, else
    # SERVICE_UNKNOWN, as a health service answers.
    return b"\x08\x01" if request == b"\x0a\x14vla.v1.PolicyService" else b"\x08\x03"


@pytest.fixture(scope="module")
def recorder():
    servicer = Recorder()
    srv = grpc.server(futures.ThreadPoolExecutor(2))
    pb_grpc.add_PolicyServiceServicer_to_server(servicer, srv)
    health = grpc.method_handlers_generic_handler("grpc.health.v1.Health", {
        "Check": grpc.unary_unary_rpc_method_handler(health_check),
    })
    srv.add_generic_rpc_handlers((health,))
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    yield servicer, port
    srv.stop(None)


def run(capsys, *argv):
    status = grpc_call.main(list(argv))
    out = capsys.readouterr()
    return status, out.out, out.err


def test_metadata_health_and_an_act_as_json(recorder, capsys):
    servicer, port = recorder
    status, out, _ = run(capsys, "--port", str(port), "--api-key", "s3cret", "GetMetadata")
    assert status == 0
    assert json.loads(out) == {"model": "recorded", "cameras": ["observation.images.scene"],
                               "action_horizon": 2, "action_dim": 3}
    assert servicer.metadata[-1]["authorization"] == "Bearer s3cret"

    request = {"session_id": "robot-1", "observation": {"images": {"observation.images.scene": {
        "height": 2, "width": 2, "data": BLACK_2X2}}, "state": [0.0, -0.12, 0.14, 0.0],
        "prompt": "pick up the red cube"}, "seed": "1"}
    status, out, _ = run(capsys, "--port", str(port), "-d", json.dumps(request), "Act")
    assert status == 0
    sent = servicer.requests[-1]
    assert sent.session_id == "robot-1" and sent.seed == 1 and sent.observation.prompt == "pick up the red cube"
    assert sent.observation.images["observation.images.scene"].data == bytes(12)
    assert list(sent.observation.state) == pytest.approx([0.0, -0.12, 0.14, 0.0])
    reply = json.loads(out)
    assert reply["session_id"] == "robot-1" and isinstance(reply["actions"], str)  # base64, as grpcurl prints
    status, out, _ = run(capsys, "--port", str(port), "-d", json.dumps(request), "--decode-actions",
                         "vla.v1.PolicyService/Act")
    assert json.loads(out)["actions"] == [[0.0, 0.25, 0.5], [0.75, 1.0, 1.25]]

    status, out, _ = run(capsys, "--port", str(port), "-d", '{"service": "vla.v1.PolicyService"}',
                         "grpc.health.v1.Health/Check")
    assert (status, json.loads(out)) == (0, {"status": "SERVING"})
    status, out, _ = run(capsys, "--port", str(port), "-d", '{"service": "other"}', "Health/Check")
    assert json.loads(out) == {"status": "SERVICE_UNKNOWN"}


def test_the_request_from_a_file_or_stdin(recorder, capsys, tmp_path, monkeypatch):
    servicer, port = recorder
    body = {"session_id": "from-file", "observation": {"images": {"scene": {"height": 2, "width": 2,
                                                                            "data": BLACK_2X2}}}}
    path = tmp_path / "act.json"
    path.write_text(json.dumps(body))
    assert run(capsys, "--port", str(port), "-d", f"@{path}", "PolicyService/Act")[0] == 0
    assert servicer.requests[-1].session_id == "from-file"
    # lowerCamelCase names are read too, as grpcurl reads them.
    camel = {"sessionId": "stdin", "observation": body["observation"]}
    monkeypatch.setattr("sys.stdin", io.StringIO(json.dumps(camel)))
    assert run(capsys, "--port", str(port), "-d", "@", "Act")[0] == 0
    assert servicer.requests[-1].session_id == "stdin"


def test_failures_say_what_failed(recorder, capsys):
    servicer, port = recorder
    # The server's status and message, exit status 1.
    status, _, err = run(capsys, "--port", str(port), "-d", "{}", "Act")
    assert status == 1
    assert err.strip() == "ERROR: INVALID_ARGUMENT: observation.images: at least one camera is needed"
    # A request that is not the method's message: the field named, nothing sent.
    before = len(servicer.requests)
    status, _, err = run(capsys, "--port", str(port), "-d", '{"observaton": {}}', "Act")
    assert status == 2 and "vla.v1.ActRequest" in err and "observaton" in err
    assert len(servicer.requests) == before
    # Unknown and streaming methods.
    status, _, err = run(capsys, "--port", str(port), "Acts")
    assert status == 2 and "no method 'Acts'" in err and "vla.v1.PolicyService/Act" in err
    status, _, err = run(capsys, "--port", str(port), "StreamAct")
    assert status == 2 and "streams" in err
    status, out, _ = run(capsys, "list")
    assert status == 0 and "grpc.health.v1.Health/Check\n" in out and "vla.v1.PolicyService/GetMetadata\n" in out


def test_the_readme_calls_against_the_server(capsys):
    server = Server()
    try:
        port = str(server.grpc_port)
        status, out, _ = run(capsys, "--host", server.grpc_host, "--port", port, "GetMetadata")
        assert status == 0
        meta = json.loads(out)
        camera = meta["cameras"][0]
        request = {"session_id": "robot-1", "observation": {"images": {camera: {
            "height": 2, "width": 2, "data": BLACK_2X2}}, "state": [0.0, -0.12, 0.14, 0.0],
            "prompt": "pick up the red cube"}, "seed": "1"}
        status, out, _ = run(capsys, "--host", server.grpc_host, "--port", port, "-d", json.dumps(request),
                             "--decode-actions", "Act")
        assert status == 0
        reply = json.loads(out)
        assert reply["session_id"] == "robot-1"
        actions = np.array(reply["actions"])
        assert actions.shape == (meta["action_horizon"], meta["action_dim"]) and np.isfinite(actions).all()
        status, out, _ = run(capsys, "--host", server.grpc_host, "--port", port, "-d",
                             '{"service": "vla.v1.PolicyService"}', "grpc.health.v1.Health/Check")
        assert (status, json.loads(out)) == (0, {"status": "SERVING"})
    finally:
        assert server.stop() == 0, "".join(server.log)


def test_over_tls_trusting_the_servers_certificate(tls_server, cert, capsys):
    port = str(tls_server.grpc_port)
    status, out, _ = run(capsys, "--host", "localhost", "--port", port, "--tls-ca", str(cert[0]), "GetMetadata")
    assert status == 0 and json.loads(out)["model"] == "tiny"
    # Plain text to a TLS port, and a certificate the system's roots do not vouch for:
    # the call fails with gRPC's status, exit 1.
    for flags in ([], ["--tls"]):
        status, _, err = run(capsys, "--host", "localhost", "--port", port, "--timeout", "10", *flags, "GetMetadata")
        assert status == 1 and err.startswith("ERROR: UNAVAILABLE"), err
    status, _, err = run(capsys, "--port", port, "--tls-ca", "no-such-ca.pem", "GetMetadata")
    assert status == 2 and "no-such-ca.pem" in err
