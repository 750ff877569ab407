"""Certificates of the dispatch server: its own, created on first start, and the clients' trust store.

* ``ensure_server_certificate`` creates a self-signed application
  certificate (RSA 2048, SHA-256, the application URI and the host names in
  its subject alternative names) and its key when either file is missing;
  an existing pair is used as it is.
* ``ClientTrust`` checks a client's application instance certificate: its
  validity period, the application URI of its CreateSession against the
  certificate, the client-auth key usage, and that it (or its CA) is in
  ``trusted_dir`` and not revoked by a CRL in ``crl_dir``. A refused
  certificate is copied to ``rejected_dir`` so an administrator can review
  it and move it to ``trusted_dir``; the store is reloaded when that
  directory changes, without a restart.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import ipaddress
import logging
import os
import socket
from pathlib import Path

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto import cert_gen
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = ["ensure_server_certificate", "ClientTrust", "subject_alt_names"]

log = logging.getLogger(__name__)

CLIENT_CHECKS = (
    CertificateValidatorOptions.TIME_RANGE
    | CertificateValidatorOptions.URI
    | CertificateValidatorOptions.EXT_KEY_USAGE
    | CertificateValidatorOptions.TRUSTED
    | CertificateValidatorOptions.REVOKED
    | CertificateValidatorOptions.PEER_CLIENT
)
"""Everything asyncua's validator offers except the strict KeyUsage bits, which some stacks' certificates lack."""


def subject_alt_names(application_uri: str, endpoint_host: str | None, extra: tuple[str, ...] = ()) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri)]
    hosts = [socket.gethostname(), "localhost", "127.0.0.1", *(h for h in (endpoint_host,) if h), *extra]
    seen: set[str] = set()
    for h in hosts:
        if h in seen or h in ("0.0.0.0", "::"):
            continue
        seen.add(h)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return names


def ensure_server_certificate(
    cert_path: Path, key_path: Path, application_uri: str, endpoint_host: str | None,
    hostnames: tuple[str, ...] = (), days: int = 730,
) -> bool:
    """Create the server's key and certificate when one is missing; True if they were created."""
    if cert_path.exists() and key_path.exists():
        return False
    key_path.parent.mkdir(parents=True, exist_ok=True)
    cert_path.parent.mkdir(parents=True, exist_ok=True)
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key,
        "oilpipe controller dispatch",
        {"organizationName": "oilpipe"},
        subject_alt_names(application_uri, endpoint_host, hostnames),
        extended=[ExtendedKeyUsageOID.SERVER_AUTH],
        days=days,
    )
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(cert_gen.dump_private_key_as_pem(key))
    cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    log.warning("created server certificate %s (valid %d days, SHA-1 thumbprint %s); give it to the clients",
                cert_path, days, hashlib.sha1(cert.public_bytes(Encoding.DER)).hexdigest())
    return True


def _cn(cert: x509.Certificate) -> str:
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else "unnamed"


def _dir_stamp(path: Path) -> tuple[float, int]:
    try:
        entries = list(path.iterdir())
    except FileNotFoundError:
        return (0.0, 0)
    return (max([path.stat().st_mtime, *(e.stat().st_mtime for e in entries)]), len(entries))


class ClientTrust:
    """The trust store for client application certificates."""

    def __init__(self, trusted_dir: Path, crl_dir: Path, rejected_dir: Path | None):
        self.trusted_dir, self.crl_dir, self.rejected_dir = trusted_dir, crl_dir, rejected_dir
        self._store = TrustStore([trusted_dir], [crl_dir])
        self._validator = CertificateValidator(CLIENT_CHECKS, self._store)
        self._stamp: tuple | None = None
        self._empty = True
        self.refused = 0

    async def load(self) -> None:
        for d in (self.trusted_dir, self.crl_dir, self.rejected_dir):
            if d is not None:
                try:
                    d.mkdir(parents=True, exist_ok=True)
                except OSError as exc:  # a read-only secret mount
                    log.info("cannot create %s: %s", d, exc)
        await self._reload_if_changed()

    async def _reload_if_changed(self) -> None:
        stamp = (_dir_stamp(self.trusted_dir), _dir_stamp(self.crl_dir))
        if stamp != self._stamp:
            # asyncua cannot build an empty store: with no trusted certificate every client is refused.
            self._empty = stamp[0][1] == 0
            if not self._empty:
                self._store = TrustStore([self.trusted_dir], [self.crl_dir])
                self._validator = CertificateValidator(CLIENT_CHECKS, self._store)
                await self._store.load()
            self._stamp = stamp
            log.info("trust store loaded from %s (%d entries)", self.trusted_dir, stamp[0][1])

    def _reject(self, cert: x509.Certificate, why: str) -> None:
        self.refused += 1
        der = cert.public_bytes(Encoding.DER)
        log.warning("client certificate refused (%s): CN=%s, SHA-1 %s", why, _cn(cert), hashlib.sha1(der).hexdigest())
        if self.rejected_dir is None:
            return
        name = "".join(c if c.isalnum() or c in "-_." else "_" for c in _cn(cert))[:48]
        try:
            (self.rejected_dir / f"{name}-{hashlib.sha1(der).hexdigest()[:16]}.der").write_bytes(der)
        except OSError as exc:
            log.info("cannot keep the refused certificate in %s: %s", self.rejected_dir, exc)

    async def validate(self, cert: x509.Certificate, app: ua.ApplicationDescription) -> None:
        """asyncua's CreateSession hook: raises ServiceError(BadCertificate...) when not acceptable."""
        await self._reload_if_changed()
        if self._empty:
            self._reject(cert, "untrusted (no trusted certificates)")
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)
        try:
            await self._validator.validate(cert, app)
        except ServiceError as exc:
            self._reject(cert, ua.StatusCode(exc.code).name)
            raise

    def check_channel_certificate(self, der: bytes) -> None:
        """The secure channel's certificate at ActivateSession (a client may leave it out of CreateSession)."""
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError as exc:
            raise ServiceError(ua.StatusCodes.BadCertificateInvalid) from exc
        now = dt.datetime.now(dt.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            self._reject(cert, "time")
            raise ServiceError(ua.StatusCodes.BadCertificateTimeInvalid)
        if self._empty or not self._store.is_trusted(cert):
            self._reject(cert, "untrusted")
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)
        if self._store.is_revoked(cert):
            self._reject(cert, "revoked")
            raise ServiceError(ua.StatusCodes.BadCertificateRevoked)
