"""Signed teleop requests: the role the teleop server acts on is the one the requester's certificate proves.

zenoh's mutual TLS authenticates the link and its access control (``runtime.roles.acl_config``) lets
each certificate's common name reach only its role's keys. zenoh does not tell the application who
sent a query, so an ACL written too wide would widen a role silently. The client therefore also signs
each request with its TLS key (ECDSA P-256, SHA-256) and sends its certificate with it; the server
checks the certificate against the robot's CA, reads the role from its common name and verifies the
signature over the request, a timestamp and a nonce (replays and stale requests are refused).

The request fields are flat (``auth_cert``, ``auth_sig``, ``auth_t``, ``auth_nonce``), base64 text,
so the bounded TELEOP_REQ JSON (4 KB, depth 2) carries them.
"""
from __future__ import annotations

import base64
import datetime as dt
import hashlib
import json
import secrets
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from runtime.roles import role_of

AUTH_FIELDS = frozenset({"auth_cert", "auth_sig", "auth_t", "auth_nonce"})
MAX_CLOCK_SKEW_S = 30.0  # a request stamped further from the robot's clock than this is refused
_MAX_NONCES = 65536
_MAX_CERTS = 256


class AuthError(ValueError):
    """A request whose signature, certificate or freshness does not check out."""


def _signed_bytes(body: dict[str, Any]) -> bytes:
    """What is signed: every field but the signature itself, canonically encoded."""
    rest = {k: v for k, v in body.items() if k != "auth_sig"}
    return json.dumps(rest, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


class RequestSigner:
    """The client's side: adds the auth fields to a request body."""

    def __init__(self, key_path: str | Path, cert_path: str | Path):
        self._key = serialization.load_pem_private_key(Path(key_path).read_bytes(), password=None)
        if not isinstance(self._key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{key_path}: an EC (P-256) private key is expected")
        cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
        self._cert_b64 = base64.b64encode(cert.public_bytes(serialization.Encoding.DER)).decode()
        self.common_name = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        self.role = role_of(self.common_name)

    def sign(self, body: dict[str, Any]) -> dict[str, Any]:
        out = {**body, "auth_cert": self._cert_b64, "auth_t": round(time.time(), 3),
               "auth_nonce": secrets.token_hex(12)}
        sig = self._key.sign(_signed_bytes(out), ec.ECDSA(hashes.SHA256()))
        out["auth_sig"] = base64.b64encode(sig).decode()
        return out


class RequestVerifier:
    """The server's side: the role a signed request proves, or ``AuthError`` saying why not.

    Verified certificates are cached by their digest, so a flood re-using one certificate costs one
    signature check per request, not a chain check."""

    def __init__(self, ca_path: str | Path):
        self._ca = x509.load_pem_x509_certificate(Path(ca_path).read_bytes())
        self._certs: OrderedDict[bytes, tuple[ec.EllipticCurvePublicKey, str, str, dt.datetime]] = OrderedDict()
        self._nonces: OrderedDict[str, float] = OrderedDict()
        self._lock = threading.Lock()

    def _certificate(self, der_b64: Any) -> tuple[ec.EllipticCurvePublicKey, str, str, dt.datetime]:
        if not isinstance(der_b64, str) or len(der_b64) > 3000:
            raise AuthError("auth_cert must be a base64 DER certificate")
        digest = hashlib.sha256(der_b64.encode()).digest()
        cached = self._certs.get(digest)
        if cached is not None:
            return cached
        try:
            cert = x509.load_der_x509_certificate(base64.b64decode(der_b64, validate=True))
            cert.verify_directly_issued_by(self._ca)
        except (ValueError, TypeError, InvalidSignature) as e:
            raise AuthError(f"certificate not issued by this robot's CA ({type(e).__name__})") from None
        now = dt.datetime.now(dt.timezone.utc)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise AuthError("certificate expired or not yet valid")
        key = cert.public_key()
        if not isinstance(key, ec.EllipticCurvePublicKey):
            raise AuthError("certificate key is not EC")
        names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        if not names:
            raise AuthError("certificate without a common name")
        cn = str(names[0].value)
        try:
            role = role_of(cn)
        except ValueError as e:
            raise AuthError(str(e)) from None
        entry = (key, cn, role, cert.not_valid_after_utc)
        self._certs[digest] = entry
        while len(self._certs) > _MAX_CERTS:
            self._certs.popitem(last=False)
        return entry

    def verify(self, body: dict[str, Any], now: float | None = None) -> tuple[str, str]:
        """(common name, role) of a signed request body; raises ``AuthError``."""
        missing = sorted(AUTH_FIELDS - body.keys())
        if missing:
            raise AuthError(f"unsigned request (missing {', '.join(missing)}): this robot requires signed requests")
        now = time.time() if now is None else now
        t, nonce, sig = body["auth_t"], body["auth_nonce"], body["auth_sig"]
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not abs(float(t) - now) <= MAX_CLOCK_SKEW_S:
            raise AuthError(f"auth_t is not within {MAX_CLOCK_SKEW_S:g} s of the robot's clock")
        if not isinstance(nonce, str) or not 8 <= len(nonce) <= 64 or not isinstance(sig, str) or len(sig) > 200:
            raise AuthError("auth_nonce (8-64 characters) or auth_sig malformed")
        with self._lock:
            key, cn, role, not_after = self._certificate(body["auth_cert"])
            if dt.datetime.now(dt.timezone.utc) > not_after:
                raise AuthError("certificate expired")
            try:
                key.verify(base64.b64decode(sig, validate=True), _signed_bytes(body), ec.ECDSA(hashes.SHA256()))
            except (ValueError, InvalidSignature):
                raise AuthError(f"bad signature for {cn}") from None
            if nonce in self._nonces:
                raise AuthError("replayed request (nonce seen before)")
            self._nonces[nonce] = now
            while self._nonces and (len(self._nonces) > _MAX_NONCES
                                    or next(iter(self._nonces.values())) < now - 2 * MAX_CLOCK_SKEW_S):
                self._nonces.popitem(last=False)
        return cn, role
