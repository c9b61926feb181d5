"""The server over TLS (``--tls-cert`` / ``--tls-key``) with a certificate made here: the
Python client over gRPC, openpi-client over wss://, Python's own HTTPS and curl (where
installed) over HTTP, and clients that skip TLS or don't trust the certificate refused."""

from __future__ import annotations

import datetime
import http.client
import ipaddress
import shutil
import ssl
import subprocess
import urllib.error
import urllib.request

import numpy as np
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from server import Server
from vla_serve import PolicyClient
from vla_serve.errors import Unavailable


@pytest.fixture(scope="module")
def cert(tmp_path_factory):
    """A self-signed certificate for localhost and 127.0.0.1, and its key: paths."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.timezone.utc)
    made = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        # An end-entity certificate: rustls' verifier (the Rust client) refuses a CA one.
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    d = tmp_path_factory.mktemp("tls")
    cert_path, key_path = d / "cert.pem", d / "key.pem"
    cert_path.write_bytes(made.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    return cert_path, key_path


@pytest.fixture(scope="module")
def tls_server(cert):
    s = Server("--tls-cert", str(cert[0]), "--tls-key", str(cert[1]))
    yield s
    assert s.stop() == 0, "".join(s.log)


def frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (32, 32, 3), dtype=np.uint8)


def test_the_client_acts_over_tls_trusting_the_certificate(tls_server, cert):
    with PolicyClient("localhost", tls_server.grpc_port, tls_ca=cert[0], timeout=30) as c:
        assert c.metadata().model == "tiny"
        r = c.act({"base_0_rgb": frame(1)}, [0.1, 0.2], "stack", session="tls", seed=3)
        assert r.actions.shape == (10, 8) and r.chunk_index == 0
    # By address too: the certificate lists 127.0.0.1.
    with PolicyClient("127.0.0.1", tls_server.grpc_port, tls_ca=str(cert[0]), timeout=30) as c:
        assert c.act({"base_0_rgb": frame(1)}, [0.1, 0.2], "stack", session="tls", seed=3).chunk_index == 1


def test_plain_text_and_an_untrusted_certificate_are_refused(tls_server):
    with PolicyClient("localhost", tls_server.grpc_port, timeout=10) as c:
        with pytest.raises(Unavailable):
            c.metadata()
    # The system's roots do not include a certificate made a moment ago.
    with PolicyClient("localhost", tls_server.grpc_port, tls=True, timeout=10) as c:
        with pytest.raises(Unavailable):
            c.metadata()
    with pytest.raises(FileNotFoundError):
        PolicyClient("localhost", tls_server.grpc_port, tls_ca="no-such-ca.pem")


def test_https_with_python_s_own_tls(tls_server, cert):
    url = f"https://localhost:{tls_server.http_port}/healthz"
    ctx = ssl.create_default_context(cafile=str(cert[0]))
    with urllib.request.urlopen(url, context=ctx, timeout=10) as r:
        assert r.read() == b"OK\n"
    with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):
        urllib.request.urlopen(url, context=ssl.create_default_context(), timeout=10)
    # Plain HTTP to the TLS port gets no HTTP answer (a TLS alert, or the connection closed).
    plain = f"http://localhost:{tls_server.http_port}/healthz"
    with pytest.raises((urllib.error.URLError, http.client.HTTPException, ConnectionError)):
        urllib.request.urlopen(plain, timeout=10)


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_curl_over_https_both_http_versions(tls_server, cert):
    def curl(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["curl", "-sS", "--max-time", "10", *args], capture_output=True, text=True
        )

    url = f"https://localhost:{tls_server.http_port}/v1/metadata"
    for version, flag in [("1.1", "--http1.1"), ("2", "--http2")]:
        r = curl("--cacert", str(cert[0]), flag, "-w", "\n%{http_version}", url)
        if version == "2" and r.returncode == 0 and r.stdout.endswith("\n1.1"):
            pytest.skip("this curl has no HTTP/2")  # built without nghttp2: h1 was tested
        assert r.returncode == 0, r.stderr
        body, got = r.stdout.rsplit("\n", 1)
        assert got == version and '"tiny"' in body
    # Not trusted without --cacert; plain HTTP gets no answer.
    assert curl(url).returncode != 0
    assert curl(f"http://localhost:{tls_server.http_port}/healthz").returncode != 0


def test_openpi_client_over_wss_trusting_the_certificate(tls_server, cert, monkeypatch):
    from openpi_client import websocket_client_policy

    # openpi-client takes a wss:// host as is; Python's default TLS context (which its
    # websocket library uses) trusts the file SSL_CERT_FILE names.
    monkeypatch.setenv("SSL_CERT_FILE", str(cert[0]))
    policy = websocket_client_policy.WebsocketClientPolicy(host="wss://localhost", port=tls_server.http_port)
    assert policy.get_server_metadata()["model"] == "tiny"
    rng = np.random.default_rng(0)
    obs = {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8),
        "prompt": "put the black bowl on the plate",
    }
    assert policy.infer(obs)["actions"].shape == (10, 7)
