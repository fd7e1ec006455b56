"""Security: loopback-only defaults, and mutual TLS that refuses a client without a valid certificate.

Certificates are generated in the test with openssl (skipped where it is missing).
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import shutil
import subprocess

import pytest
import zenoh

from swarmslam.common.bus import Bus, make_config
from swarmslam.common.cli.busopts import bus_extra
from swarmslam.common.runtime.launcher import free_port
from tests.waiting import wait_until


def _received(bus: Bus, until: bytes, timeout: float = 30.0) -> list[bytes]:
    """Everything ``bus`` receives up to and including ``until``; TimeoutError if it never comes."""
    got: list[bytes] = []

    def arrived() -> bool:
        with contextlib.suppress(queue.Empty):
            got.append(bus.inbox.get(timeout=0.05)[1])
        return until in got

    wait_until(arrived, timeout, f"{until!r} to arrive")
    return got


def test_default_endpoints_are_loopback_only():
    conf = make_config()
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    assert conf.get_json("scouting/multicast/enabled") == "false"


def _openssl(*args: str, cwd) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _ca(d, name: str) -> None:
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.pem",
        "-days",
        "2",
        "-subj",
        f"/CN={name}",
        cwd=d,
    )


def _cert(d, ca: str, name: str) -> None:
    (d / f"{name}.ext").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth,clientAuth\n"
    )
    _openssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.csr",
        "-subj",
        "/CN=localhost",
        cwd=d,
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        f"{name}.csr",
        "-CA",
        f"{ca}.pem",
        "-CAkey",
        f"{ca}.key",
        "-CAcreateserial",
        "-out",
        f"{name}.pem",
        "-days",
        "2",
        "-extfile",
        f"{name}.ext",
        cwd=d,
    )


@pytest.fixture
def pki(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to generate test certificates")
    _ca(tmp_path, "ca")
    _ca(tmp_path, "rogue")
    for name in ("router", "alice", "bob"):
        _cert(tmp_path, "ca", name)
    _cert(tmp_path, "rogue", "mallory")
    return tmp_path


def _tls(d, cert: str | None, ca: str = "ca") -> dict:
    ns = argparse.Namespace(lease_ms=None, tls_ca=str(d / f"{ca}.pem"), tls_cert=None, tls_key=None)
    if cert:
        ns.tls_cert, ns.tls_key = str(d / f"{cert}.pem"), str(d / f"{cert}.key")
    return bus_extra(ns)


@pytest.mark.zenoh
def test_mutual_tls_admits_only_clients_with_a_valid_certificate(pki):
    ep = f"tls/localhost:{free_port()}"
    router = Bus("sec", "router", listen=[ep], mode="router", extra=_tls(pki, "router"))
    try:
        bob = Bus("sec", "bob", connect=[ep], mode="client", extra=_tls(pki, "bob"))
        bob.subscribe(["t"])
        alice = Bus("sec", "alice", connect=[ep], mode="client", extra=_tls(pki, "alice"))
        alice.probe(["t"], {"bob": ["t"]}, timeout=30)  # bob's subscription has reached alice
        alice.publish("t", b"hello")
        refused = 0
        for extra in (_tls(pki, None), _tls(pki, "mallory", ca="ca")):  # no client certificate; a rogue CA's
            try:
                intruder = Bus("sec", "intruder", connect=[ep], mode="client", extra=extra)
            except zenoh.ZError:
                refused += 1
                continue
            intruder.publish("t", b"intrusion")
            intruder.close()
        alice.publish("t", b"bye")  # the last message: once it is in, the intruders had their chance
        assert _received(bob, b"bye") == [b"hello", b"bye"]
        assert refused == 2, "a client without a valid certificate must not open a session"
        alice.close()
        bob.close()
    finally:
        router.close()


def test_tls_options_must_come_together():
    ns = argparse.Namespace(lease_ms=None, tls_ca="ca.pem", tls_cert="c.pem", tls_key=None)
    with pytest.raises(ValueError, match="together"):
        bus_extra(ns)


ACL = """{ access_control: { enabled: true, default_permission: "deny",
  rules: [{ id: "runs", messages: ["put", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber"],
            flows: ["ingress", "egress"], permission: "allow",
            key_exprs: ["swarmslam/allowed/**", "swarmslam/allowed/@live/**", "swarmslam/allowed/@handshake/**"] }],
  subjects: [{ id: "everyone" }],
  policies: [{ rules: ["runs"], subjects: ["everyone"] }] } }"""


@pytest.mark.zenoh
def test_router_access_control_blocks_other_key_spaces(tmp_path):
    acl = tmp_path / "acl.json5"
    acl.write_text(ACL)
    ep = f"tcp/127.0.0.1:{free_port()}"
    conf = make_config(listen=[ep], mode="router", base=zenoh.Config.from_file(str(acl)))
    with zenoh.open(conf):
        for run_id, expected in (("allowed", [b"ok"]), ("forbidden", [])):
            sub = Bus(run_id, "sub", connect=[ep], mode="client")
            pub = Bus(run_id, "pub", connect=[ep], mode="client")
            sub.subscribe(["t"])
            if expected:
                pub.probe(["t"], {"sub": ["t"]}, timeout=30)  # the route is open
                pub.publish("t", b"ok")
                assert _received(sub, b"ok") == expected, run_id
            else:  # denied: not even a probe gets through, however long it is repeated
                with pytest.raises(TimeoutError, match="no route"):
                    pub.probe(["t"], {"sub": ["t"]}, timeout=3)
                pub.publish("t", b"ok")
                with pytest.raises(TimeoutError):  # a second of probes behind it: "ok" had its time
                    pub.probe(["t"], {"sub": ["t"]}, timeout=1)
                assert sub.inbox.empty(), run_id
            pub.close()
            sub.close()
