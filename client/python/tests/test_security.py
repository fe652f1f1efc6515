"""Bearer tokens and TLS against a real server (`serve --auth-token-file`, `--tls-cert`,
`--tls-key`), with a CA and a server certificate for localhost made at test time."""

from __future__ import annotations

import numpy as np
import pytest
import trustme

import canopy

TOKEN = "canopy-test-token-0123456789"
WALL = np.array([[5.0, -1 + 0.1 * i, 0.1 * j] for i in range(20) for j in range(20)], np.float32)


@pytest.fixture
def token_file(tmp_path):
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")
    return path


@pytest.fixture
def tls_files(tmp_path):
    """(CA PEM bytes, cert path, key path, another CA's PEM bytes)."""
    ca = trustme.CA()
    cert = ca.issue_cert("localhost", "127.0.0.1")
    cert_path, key_path = tmp_path / "server.pem", tmp_path / "server.key"
    cert_path.write_bytes(b"".join(p.bytes() for p in cert.cert_chain_pems))
    key_path.write_bytes(cert.private_key_pem.bytes())
    return ca.cert_pem.bytes(), cert_path, key_path, trustme.CA().cert_pem.bytes()


def expect_unauthenticated(call, needle: str) -> None:
    with pytest.raises(canopy.Unauthenticated) as e:
        call()
    assert needle in e.value.message, e.value.message
    assert TOKEN not in str(e.value)


def test_every_call_needs_the_token_but_health(start_server, token_file):
    server = start_server("--auth-token-file", str(token_file))
    anonymous = server.client()
    wrong = server.client(token="not-" + TOKEN)
    # Health stays open: orchestrators probe without secrets.
    anonymous.wait_until_serving(timeout_s=10)
    assert wrong.serving()
    for client, needle in [(anonymous, "missing bearer token"), (wrong, "invalid bearer token")]:
        expect_unauthenticated(client.info, needle)
        expect_unauthenticated(lambda: client.ingest(WALL, origin=(0, 0, 0.5)), needle)
        expect_unauthenticated(lambda: client.query_boxes([0, 0, 0, 1, 1, 1]), needle)
        expect_unauthenticated(lambda: client.plan((0, 0, 0.5), (3, 0, 0.5)), needle)
        expect_unauthenticated(lambda: client.export(canopy.MapFormat.BT), needle)
        # Raw stubs on the client's channel carry the client's token (here: none or wrong).
        expect_unauthenticated(
            lambda: client.raw("GetMapInfo", canopy.v1.map_pb2.GetMapInfoRequest()), needle
        )

    right = server.client(token=canopy.read_token(token_file))
    assert right.info().frames_ingested == 0
    ack = right.ingest(WALL, origin=(0, 0, 0.5))
    assert ack.points_used == len(WALL)
    assert right.query_points([[5.05, 0.05, 0.55]]).states[0] == canopy.Occupancy.OCCUPIED
    assert right.raw("GetMapInfo", canopy.v1.map_pb2.GetMapInfoRequest()).frames_ingested == 1
    assert right.plan((0, 0, 0.5), (3, 0, 0.5)).status in set(canopy.PlanStatus)
    # The refused calls changed nothing.
    assert right.info().map_version == ack.map_version == 1


def test_tls_with_the_servers_ca(start_server, tls_files, token_file):
    ca_pem, cert, key, other_ca = tls_files
    server = start_server(
        "--tls-cert", str(cert), "--tls-key", str(key), "--auth-token-file", str(token_file)
    )
    # By name (the certificate's DNS name), with a CA given as bytes; a bare host:port
    # with a CA means TLS.
    client = canopy.Client(f"localhost:{server.port}", ca_cert=ca_pem, token=TOKEN)
    client.wait_until_serving(timeout_s=10)
    assert client.ingest(WALL, origin=(0, 0, 0.5)).map_version == 1
    assert client.query_boxes([4.9, -1, 0, 5.1, 1, 1])[0] == canopy.Occupancy.OCCUPIED
    # By IP with an https:// address and the CA as a file, the name checked explicitly.
    ca_path = cert.parent / "ca.pem"
    ca_path.write_bytes(ca_pem)
    by_ip = canopy.Client(
        f"https://{server.addr}", ca_cert=ca_path, server_name="localhost", token=TOKEN
    )
    assert by_ip.info().frames_ingested == 1
    # TLS and still the token: without it, refused.
    expect_unauthenticated(
        canopy.Client(f"localhost:{server.port}", ca_cert=ca_pem).info, "missing bearer token"
    )

    # A CA that did not sign the server's certificate: no connection.
    untrusted = canopy.Client(
        f"localhost:{server.port}", ca_cert=other_ca, token=TOKEN, timeout_s=5
    )
    with pytest.raises(canopy.Unavailable):
        untrusted.info()
    # Plaintext to a TLS server: no connection either.
    plaintext = canopy.Client(server.addr, token=TOKEN, timeout_s=5)
    with pytest.raises(canopy.Unavailable):
        plaintext.info()
    with pytest.raises(canopy.ArgumentError, match="ca_cert"):
        canopy.Client(f"localhost:{server.port}", ca_cert=b"not a certificate")
    with pytest.raises(canopy.ArgumentError, match="TLS settings"):
        canopy.Client(f"http://{server.addr}", ca_cert=ca_pem)
    assert client.info().map_version == 1
