"""Python client for vla-serve, the inference server for pi0-family robot policies."""

from .broker import ActionBroker, Switch
from .client import ActResult, Metadata, PolicyClient
from .errors import (
    DeadlineExceeded,
    InvalidArgument,
    NotFound,
    Overloaded,
    Unauthenticated,
    Unavailable,
    VlaServeError,
)

__all__ = [
    "ActionBroker",
    "ActResult",
    "DeadlineExceeded",
    "InvalidArgument",
    "Metadata",
    "NotFound",
    "Overloaded",
    "PolicyClient",
    "Switch",
    "Unauthenticated",
    "Unavailable",
    "VlaServeError",
]
