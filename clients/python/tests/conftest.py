"""Fixtures: a vla-serve server (the `tiny` model) on free loopback ports per test module."""

import pytest

from server import Server


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    assert s.stop() == 0, "".join(s.log)


@pytest.fixture(scope="module")
def keyed_server():
    s = Server("--api-key", "s3cret")
    yield s
    assert s.stop() == 0, "".join(s.log)
