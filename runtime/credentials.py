"""``guidewalk-credentials``: the certificates a deployment needs for zenoh's mutual TLS.

One command makes a CA, the robot's key and certificate, and one client key and certificate per
operator role (``operator``, ``observer``, ``estop``), with the role as the certificate's common name
prefix (``operator``, ``operator-alice``, ...), which is what zenoh's access control and the teleop
server both read. Keys are written 0600 in a 0700 folder; nothing is ever overwritten.

zenoh's TLS (rustls) accepts only X.509 v3 certificates with subjectAltName and extendedKeyUsage;
with anything less the handshake fails without an error message and queries get no reply, so every
certificate here carries both (serverAuth and clientAuth: every zenoh peer is client and server).
"""
from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from runtime.roles import ROLES, role_of

ROBOT_NAME = "robot"


@dataclass(frozen=True)
class Identity:
    """Where one identity's files are."""

    name: str
    key: Path
    cert: Path
    ca: Path


def _write(path: Path, data: bytes, mode: int) -> None:
    if path.exists():
        raise FileExistsError(f"{path} exists: credentials are never overwritten (remove it first)")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # the umask must not widen or narrow it


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "GuideWalk-Kuavo"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _builder(subject: str, issuer: x509.Name, key: ec.EllipticCurvePrivateKey, days: int) -> x509.CertificateBuilder:
    """Subject, issuer, key, a random serial, and a validity from five minutes ago (clock skew) for ``days``."""
    now = dt.datetime.now(dt.timezone.utc)
    return (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(issuer)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days)))


def _key_usage(**allowed: bool) -> x509.KeyUsage:
    flags = dict.fromkeys(("digital_signature", "content_commitment", "key_encipherment", "data_encipherment",
                           "key_agreement", "key_cert_sign", "crl_sign", "encipher_only", "decipher_only"), False)
    return x509.KeyUsage(**{**flags, **allowed})


def make_ca(days: int = 3650) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    cert = (_builder("guidewalk-ca", _name("guidewalk-ca"), key, days)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_key_usage(digital_signature=True, key_cert_sign=True, crl_sign=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_leaf(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, cn: str,
              hosts: tuple[str, ...] = ("localhost", "127.0.0.1"), days: int = 825
              ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A v3 leaf for one zenoh peer: SAN (DNS names and IPs), EKU serverAuth + clientAuth."""
    key = _new_key()
    san: list[x509.GeneralName] = []
    for h in hosts:
        try:
            san.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            san.append(x509.DNSName(h))
    cert = (_builder(cn, ca_cert.subject, key, days)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(_key_usage(digital_signature=True, key_agreement=True), critical=True)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def write_deployment(out: Path, clients: dict[str, str], robot_hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
                     client_hosts: tuple[str, ...] = ("localhost", "127.0.0.1")) -> dict[str, Identity]:
    """CA, robot and the named clients (name -> its common name, whose prefix is its role) under ``out``.

    Returns the identities by name (``"robot"`` and each client). The CA's key stays in ``out/ca``: keep
    it off the robot once the certificates are issued.
    """
    for name, cn in clients.items():
        role_of(cn)  # refuses a name without a role
        if not name.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"client name {name!r}: letters, digits, - and _ only")
    out.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(out, 0o700)
    ca_dir = out / "ca"
    ca_dir.mkdir(exist_ok=True, mode=0o700)
    ca_key, ca_cert = make_ca()
    ca_pem = ca_cert.public_bytes(serialization.Encoding.PEM)
    _write(ca_dir / "ca.key", _pem_key(ca_key), 0o600)
    _write(ca_dir / "ca.pem", ca_pem, 0o644)
    made: dict[str, Identity] = {}
    for name, cn, hosts in [(ROBOT_NAME, ROBOT_NAME, robot_hosts)] + [(n, c, client_hosts) for n, c in clients.items()]:
        d = out / name
        d.mkdir(exist_ok=True, mode=0o700)
        key, cert = make_leaf(ca_key, ca_cert, cn, hosts)
        ident = Identity(cn, d / f"{name}.key", d / f"{name}.pem", d / "ca.pem")
        _write(ident.key, _pem_key(key), 0o600)
        _write(ident.cert, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(ident.ca, ca_pem, 0o644)
        made[name] = ident
    return made


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="guidewalk-credentials", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="folder to create (0700)")
    p.add_argument("--client", action="append", default=[], metavar="NAME=ROLE",
                   help=f"a client and its role ({', '.join(ROLES)}); repeat. Default: one of each role")
    p.add_argument("--robot-host", action="append", default=[], metavar="HOST",
                   help="a DNS name or IP the robot is reached at (default localhost, 127.0.0.1); repeat")
    args = p.parse_args(argv)
    clients: dict[str, str] = {}
    try:
        for item in args.client or [f"{r}={r}" for r in ROLES]:
            name, sep, role = item.partition("=")
            if not sep or role not in ROLES:
                raise ValueError(f"--client {item!r}: NAME=ROLE with ROLE one of {', '.join(ROLES)}")
            clients[name] = role if name == role else f"{role}-{name}"
        made = write_deployment(args.out, clients, tuple(args.robot_host) or ("localhost", "127.0.0.1"))
    except (ValueError, FileExistsError, OSError) as e:
        print(f"guidewalk-credentials: {e}", file=sys.stderr)
        return 2
    for name, ident in made.items():
        print(f"{name:12s} CN={ident.name:20s} key {ident.key}  cert {ident.cert}  ca {ident.ca}")
    print(f"CA key: {args.out / 'ca' / 'ca.key'} (keep it off the robot)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
