"""Teleop over zenoh's mutual TLS on 127.0.0.1 with access control and signed requests: who is refused,
who is served, and that a misconfigured ACL still cannot widen a role."""
from __future__ import annotations

import json
import os
import stat
import time
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from drivers import wire
from drivers.zenoh_link import Keys, TlsFiles, free_port, open_session
from runtime.credentials import write_deployment
from runtime.roles import acl_config, role_key
from runtime.teleop import TeleopBounds, TeleopRequest, TeleopServer
from runtime.teleop_auth import RequestSigner, RequestVerifier
from runtime.teleop_cli import main as teleop_main
from runtime.teleop_cli import query

CLIENTS = {"operator": "operator", "observer": "observer", "estop": "estop"}


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("creds")
    made = write_deployment(root / "site", CLIENTS)
    rogue = write_deployment(root / "rogue", {"operator": "operator"})  # the same names, another CA
    return {"site": made, "rogue": rogue, "root": root}


def _tls(ident) -> TlsFiles:
    return TlsFiles(ident.ca, ident.key, ident.cert)


class TlsServer:
    def __init__(self, creds: dict, acl: dict | None = None):
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.keys = Keys(f"tls{free_port()}")
        robot = creds["site"]["robot"]
        acl = acl if acl is not None else acl_config(self.keys.prefix, {r: [r] for r in CLIENTS})
        self.session = open_session(listen=[self.endpoint], tls=_tls(robot), acl=acl, max_message_size=65536)
        self.handled: list[TeleopRequest] = []
        self.server = TeleopServer(self.session, self.keys, TeleopBounds(), self.handle, lambda: {"state": "STAND"},
                                   lambda: (0.0, 0.0, 0.0), verifier=RequestVerifier(robot.ca))
        self.server.start()

    def handle(self, req: TeleopRequest) -> tuple[bool, str]:
        self.handled.append(req)
        return True, "ok"

    def close(self) -> None:
        self.server.stop()
        self.session.close()


@pytest.fixture
def server(creds) -> Iterator[TlsServer]:
    s = TlsServer(creds)
    yield s
    s.close()


def _ask(session, prefix: str, role: str, body: dict, signer: RequestSigner | None, timeout_s: float = 4.0) -> dict:
    body = signer.sign(body) if signer is not None else body
    return query(session, role_key(prefix, role), wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, body), 1), timeout_s)


GOAL = {"op": "goal", "client": "c", "seq": 1, "x": 1.0, "y": 0.0, "yaw": 0.0}
ESTOP = {"op": "estop", "client": "c", "seq": 2}


def test_credentials_are_v3_with_san_and_both_ekus_and_keys_are_private(creds) -> None:
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    ident = creds["site"]["operator"]
    cert = x509.load_pem_x509_certificate(ident.cert.read_bytes())
    assert cert.version == x509.Version.v3
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
    assert cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    for path in (ident.key, creds["site"]["robot"].key, creds["root"] / "site" / "ca" / "ca.key"):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, path
    with pytest.raises(FileExistsError):  # never overwritten
        write_deployment(creds["root"] / "site", CLIENTS)


def test_an_operator_and_an_estop_pendant_are_served(server: TlsServer, creds) -> None:
    site = creds["site"]
    with open_session(connect=[server.endpoint], tls=_tls(site["operator"])) as op:
        assert _ask(op, server.keys.prefix, "operator", GOAL, RequestSigner(site["operator"].key, site["operator"].cert))["accepted"]
    with open_session(connect=[server.endpoint], tls=_tls(site["estop"])) as pendant:
        signer = RequestSigner(site["estop"].key, site["estop"].cert)
        assert _ask(pendant, server.keys.prefix, "estop", ESTOP, signer)["accepted"]
        status = _ask(pendant, server.keys.prefix, "estop", {"op": "status", "client": "pendant", "seq": 3}, signer)
        assert status["accepted"] and status["status"]["state"] == "STAND"
    assert [r.op for r in server.handled] == ["goal", "estop"]


def test_a_client_without_a_certificate_gets_nothing(server: TlsServer, creds) -> None:
    cfg = zenoh.Config()  # TLS to the robot, trusting its CA, but no client certificate of its own
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([server.endpoint]))
    cfg.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(creds["site"]["operator"].ca)}))
    with zenoh.open(cfg) as s:
        with pytest.raises(TimeoutError):
            _ask(s, server.keys.prefix, "estop", ESTOP, None, timeout_s=2.0)
    assert server.handled == []


def test_a_certificate_from_another_ca_gets_nothing(server: TlsServer, creds) -> None:
    rogue = creds["rogue"]["operator"]
    with open_session(connect=[server.endpoint], tls=_tls(rogue)) as s:
        with pytest.raises(TimeoutError):
            _ask(s, server.keys.prefix, "operator", GOAL, RequestSigner(rogue.key, rogue.cert), timeout_s=2.0)
    assert server.handled == []


def test_an_observer_cannot_send_goal_or_reset(server: TlsServer, creds) -> None:
    obs = creds["site"]["observer"]
    signer = RequestSigner(obs.key, obs.cert)
    with open_session(connect=[server.endpoint], tls=_tls(obs)) as s:
        for body in (GOAL, {"op": "reset", "client": "c", "seq": 5}):
            with pytest.raises(TimeoutError):  # zenoh's ACL: the operator's key is out of its reach
                _ask(s, server.keys.prefix, "operator", body, signer, timeout_s=2.0)
        rep = _ask(s, server.keys.prefix, "observer", GOAL, signer)  # its own key: the server refuses the op
        assert not rep["accepted"] and rep["reason"].startswith("forbidden:")
        assert _ask(s, server.keys.prefix, "observer", {"op": "status", "client": "c", "seq": 6}, signer)["accepted"]
        sub = s.declare_subscriber(server.keys.status, zenoh.handlers.FifoChannel(4))  # the 10 Hz stream reaches it
        deadline = time.monotonic() + 5.0
        while (sample := sub.try_recv()) is None:
            assert time.monotonic() < deadline, "no status sample reached the observer"
            time.sleep(0.02)
        assert wire.decode(sample.payload.to_bytes(), wire.MsgType.STATUS)[1].body["state"] == "STAND"
        sub.undeclare()
    assert server.handled == []


def test_a_wide_open_acl_still_cannot_widen_a_role(creds) -> None:
    s = TlsServer(creds, acl={"enabled": True, "default_permission": "allow", "rules": [], "subjects": [], "policies": []})
    try:
        obs = creds["site"]["observer"]
        with open_session(connect=[s.endpoint], tls=_tls(obs)) as c:
            rep = _ask(c, s.keys.prefix, "operator", GOAL, RequestSigner(obs.key, obs.cert))
            assert not rep["accepted"] and rep["reason"].startswith("forbidden:"), rep
            unsigned = _ask(c, s.keys.prefix, "operator", GOAL, None)
            assert not unsigned["accepted"] and unsigned["reason"].startswith("unauthenticated:"), unsigned
            op = creds["site"]["operator"]
            signed = RequestSigner(op.key, op.cert).sign(GOAL)
            payload = wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, signed), 1)
            key = role_key(s.keys.prefix, "operator")
            assert query(c, key, payload, 4.0)["accepted"]
            replay = query(c, key, payload, 4.0)
            assert not replay["accepted"] and "replayed" in replay["reason"]
            tampered = wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, {**signed, "x": 5.0}), 1)
            assert "bad signature" in query(c, key, tampered, 4.0)["reason"]
        assert [r.op for r in s.handled] == ["goal"]
    finally:
        s.close()


def test_the_teleop_cli_signs_with_its_certificate(server: TlsServer, creds, capsys) -> None:
    est = creds["site"]["estop"]
    args = ["--endpoint", server.endpoint, "--prefix", server.keys.prefix, "--key", str(est.key), "--cert", str(est.cert),
            "--ca", str(est.ca), "--timeout", "5"]
    assert teleop_main(args + ["estop"]) == 0
    assert teleop_main(args + ["goal", "1", "0", "0"]) == 2  # a pendant may not: refused before sending
    assert "estop may not goal" in capsys.readouterr().err
    assert [r.op for r in server.handled] == ["estop"]


def test_a_key_readable_by_others_is_refused(creds, tmp_path) -> None:
    ident = creds["site"]["operator"]
    leaky = tmp_path / "leaky.key"
    leaky.write_bytes(Path(ident.key).read_bytes())
    leaky.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        TlsFiles(ident.ca, leaky, ident.cert).validate()


def test_the_runtime_drives_an_emulator_over_mutual_tls_and_a_plaintext_link_is_refused(creds, tmp_path) -> None:
    import subprocess
    import sys

    site = creds["site"]
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    robot, op = site["robot"], site["operator"]
    emu = subprocess.Popen([sys.executable, "-m", "sim_hw.cli", "--scene", "flat", "--endpoint", endpoint, "--prefix", "tlsemu",
                            "--harness", "--quiet", "--motor-timeout-ms", "600", "--tls-ca", str(robot.ca),
                            "--tls-key", str(robot.key), "--tls-cert", str(robot.cert)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        base = [sys.executable, "-m", "runtime.cli", "--sim", "--rig", "desktop", "--stand-only", "--prefix", "tlsemu",
                "--no-status", "--teleop-endpoint", f"tcp/127.0.0.1:{free_port()}"]
        plain = subprocess.run(base + ["--connect", f"tcp/192.0.2.1:{port}", "--out", str(tmp_path / "p")],
                               capture_output=True, text=True, timeout=60)
        assert plain.returncode == 2 and "tls/HOST:PORT" in plain.stderr, plain.stderr[-500:]
        run = subprocess.run(base + ["--connect", endpoint, "--tls-ca", str(op.ca), "--tls-key", str(op.key),
                                     "--tls-cert", str(op.cert), "--duration", "6", "--out", str(tmp_path / "r")],
                             capture_output=True, text=True, timeout=120)
        events = json.loads((tmp_path / "r" / "events.json").read_text())
        assert any(e["kind"] == "harness" for e in events), (run.stderr[-1500:], events[-5:])  # it stood up
        assert run.returncode == 0, run.stderr[-1500:]
    finally:
        emu.terminate()
        emu.wait(timeout=20)
