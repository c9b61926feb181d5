"""One gRPC call to vla-serve from the shell, JSON in and JSON out, with nothing beyond
what the client installs (a stand-in for grpcurl where it is not packaged).

    python -m vla_serve.grpc_call list
    python -m vla_serve.grpc_call GetMetadata
    python -m vla_serve.grpc_call -d '{"session_id": "robot-1", "observation": {...}}' Act
    python -m vla_serve.grpc_call -d '{"service": "vla.v1.PolicyService"}' grpc.health.v1.Health/Check

A method is named as grpcurl names it (``vla.v1.PolicyService/Act``), by its service's
last name (``PolicyService/Act``, ``Health/Check``), or alone (``Act``, ``Check``). The
request is the method's message in protobuf's JSON mapping, as grpcurl reads it (field
names as in the proto or in lowerCamelCase, ``bytes`` in base64, 64-bit integers as
numbers or strings); ``-d @FILE`` reads it from a file and ``-d @`` from stdin, and no
``-d`` sends the empty message. The reply is printed the same way, with the proto's
field names; ``--decode-actions`` prints an Act's chunk as rows of numbers instead of
its base64 bytes. ``--tls`` / ``--tls-ca PEM`` reach a server started with
``--tls-cert`` (grpcurl without ``-plaintext``, and with ``-cacert``). A call that fails
prints its status code and message on stderr and exits with status 1.

Unary methods only: ``StreamAct`` and ``Health/Watch`` stream (``PolicyClient`` makes
streams from Python), and LeRobot's ``transport.AsyncInference`` carries pickles.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from typing import Optional

import grpc
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

from ._proto import policy_pb2


def _health_file() -> descriptor_pb2.FileDescriptorProto:
    """grpc.health.v1 (the standard health service) as a descriptor, so that its two
    messages have a JSON form without the grpcio-health-checking package."""
    f = descriptor_pb2.FileDescriptorProto(name="grpc/health/v1/health.proto", package="grpc.health.v1",
                                           syntax="proto3")
    request = f.message_type.add(name="HealthCheckRequest")
    request.field.add(name="service", json_name="service", number=1,
                      type=descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
                      label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
    response = f.message_type.add(name="HealthCheckResponse")
    status = response.enum_type.add(name="ServingStatus")
    for number, name in enumerate(("UNKNOWN", "SERVING", "NOT_SERVING", "SERVICE_UNKNOWN")):
        status.value.add(name=name, number=number)
    response.field.add(name="status", json_name="status", number=1,
                       type=descriptor_pb2.FieldDescriptorProto.TYPE_ENUM,
                       type_name=".grpc.health.v1.HealthCheckResponse.ServingStatus",
                       label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
    service = f.service.add(name="Health")
    service.method.add(name="Check", input_type=".grpc.health.v1.HealthCheckRequest",
                       output_type=".grpc.health.v1.HealthCheckResponse")
    service.method.add(name="Watch", input_type=".grpc.health.v1.HealthCheckRequest",
                       output_type=".grpc.health.v1.HealthCheckResponse", server_streaming=True)
    return f


@functools.lru_cache(maxsize=1)
def services() -> tuple:
    """The service descriptors this tool calls: vla-serve's API and gRPC health."""
    # A pool of its own: the health messages must not clash with grpcio-health-checking's
    # registration of the same names in the default pool.
    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(_health_file().SerializeToString())
    health = pool.FindServiceByName("grpc.health.v1.Health")
    return (policy_pb2.DESCRIPTOR.services_by_name["PolicyService"], health)


class UsageError(Exception):
    pass


def find_method(name: str):
    """The method descriptor ``name`` names (see the module's docstring)."""
    service_name, _, method_name = name.rpartition("/")
    candidates = []
    for service in services():
        if service_name and service_name not in (service.full_name, service.name):
            continue
        method = service.methods_by_name.get(method_name)
        if method is not None:
            candidates.append(method)
    if not candidates:
        known = ", ".join(f"{s.full_name}/{m.name}" for s in services() for m in s.methods)
        raise UsageError(f"no method {name!r}; known: {known}")
    if len(candidates) > 1:
        raise UsageError(f"{name!r} is ambiguous: " + ", ".join(m.full_name for m in candidates))
    method = candidates[0]
    if method.client_streaming or method.server_streaming:
        raise UsageError(f"{method.containing_service.full_name}/{method.name} streams; this tool makes "
                         "unary calls only (PolicyClient streams from Python)")
    return method


def read_request(data: Optional[str]) -> str:
    if data is None:
        return "{}"
    if data == "@":
        return sys.stdin.read()
    if data.startswith("@"):
        try:
            with open(data[1:], encoding="utf-8") as f:
                return f.read()
        except OSError as e:
            raise UsageError(f"-d {data}: {e}") from None
    return data


def call(target: str, method, request_json: str, api_key: Optional[str] = None, timeout: Optional[float] = None,
         decode_actions: bool = False, tls: bool = False, tls_ca: Optional[str] = None) -> dict:
    """Makes the call and answers the reply as a JSON-ready dict (raises grpc.RpcError).
    ``tls`` checks the server's certificate against the system's roots, ``tls_ca``
    against that PEM file (for a self-signed server, its own certificate)."""
    request_class = message_factory.GetMessageClass(method.input_type)
    response_class = message_factory.GetMessageClass(method.output_type)
    try:
        request = json_format.Parse(request_json, request_class())
    except json_format.ParseError as e:
        raise UsageError(f"the request is not a {method.input_type.full_name} in JSON: {e}") from None
    metadata = [("authorization", f"Bearer {api_key}")] if api_key else []
    # The limits PolicyClient sets: an Act's images can be a few MB.
    options = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)]
    if tls or tls_ca is not None:
        try:
            roots = open(tls_ca, "rb").read() if tls_ca is not None else None
        except OSError as e:
            raise UsageError(f"--tls-ca {tls_ca}: {e}") from None
        channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=roots), options=options)
    else:
        channel = grpc.insecure_channel(target, options=options)
    with channel:
        rpc = channel.unary_unary(
            f"/{method.containing_service.full_name}/{method.name}",
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=response_class.FromString,
        )
        reply = rpc(request, metadata=metadata, timeout=timeout)
    out = json_format.MessageToDict(reply, preserving_proto_field_name=True)
    if decode_actions and isinstance(reply, policy_pb2.ActResponse):
        chunk = np.frombuffer(reply.actions, dtype="<f4")
        if chunk.size != reply.horizon * reply.action_dim:
            raise ValueError(f"{chunk.size} actions for a ({reply.horizon}, {reply.action_dim}) chunk")
        out["actions"] = chunk.reshape(reply.horizon, reply.action_dim).astype(float).tolist()
    return out


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vla_serve.grpc_call", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("method", help="the method to call (e.g. GetMetadata, Act, grpc.health.v1.Health/Check), or "
                                   "`list` for every method")
    ap.add_argument("-d", "--data", default=None, metavar="JSON",
                    help="the request in JSON, @FILE to read it from a file, @ from stdin (default: {})")
    ap.add_argument("--host", default="localhost", help="the server's host (default: localhost)")
    ap.add_argument("--port", type=int, default=50051, help="the server's gRPC port (default: 50051)")
    ap.add_argument("--api-key", default=None, help="sent as `authorization: Bearer KEY`, for a keyed server")
    ap.add_argument("--tls", action="store_true",
                    help="TLS, for a server started with --tls-cert: its certificate checked against the system's "
                         "roots (grpcurl without -plaintext)")
    ap.add_argument("--tls-ca", default=None, metavar="PEM",
                    help="TLS, the server's certificate checked against this file (for a self-signed server, its "
                         "own certificate: grpcurl's -cacert)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds before the call fails (default: 120)")
    ap.add_argument("--decode-actions", action="store_true",
                    help="print an Act's actions as rows of numbers, not base64 bytes")
    args = ap.parse_args(argv)
    if args.method == "list":
        for service in services():
            for m in service.methods:
                kind = " (streaming: not callable here)" if m.client_streaming or m.server_streaming else ""
                print(f"{service.full_name}/{m.name}{kind}")
        return 0
    try:
        method = find_method(args.method)
        reply = call(f"{args.host}:{args.port}", method, read_request(args.data), api_key=args.api_key,
                     timeout=args.timeout, decode_actions=args.decode_actions, tls=args.tls, tls_ca=args.tls_ca)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except grpc.RpcError as e:
        print(f"ERROR: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
