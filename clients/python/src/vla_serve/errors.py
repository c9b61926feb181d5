"""Python exceptions for the server's gRPC status codes, carrying its message."""

from __future__ import annotations

import grpc


class VlaServeError(Exception):
    """Any error the server (or the connection) reported."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class InvalidArgument(VlaServeError):
    """Bad input; the message names the field."""


class Unauthenticated(VlaServeError):
    """Missing or wrong API key."""


class NotFound(VlaServeError):
    """Unknown session."""


class Overloaded(VlaServeError):
    """The request queue is full, or the message is over the size cap."""


class DeadlineExceeded(VlaServeError):
    pass


class Unavailable(VlaServeError):
    """The server is shutting down or cannot be reached."""


_BY_CODE = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.RESOURCE_EXHAUSTED: Overloaded,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
}


def from_rpc_error(e: grpc.RpcError) -> VlaServeError:
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    message = e.details() if hasattr(e, "details") else str(e)
    return _BY_CODE.get(code, VlaServeError)(code, message or str(code))
