"""Fleet credentials: a fleet CA and one certificate per node, for Zenoh's mutual TLS.

Every node of a deployment proves who it is to the Zenoh router with a certificate whose
common name is its node name, signed by the fleet's CA; the router's access control
(docs/architecture.md, "Zenoh key space") grants each name its keys. Node names:

==================  ==============================================================
``gcs``             the ground station
``vehicle-<sysid>`` one vehicle's detector and liveliness, sysid 1..255
``tracker``         the target tracker
``viewer-<name>``   a dashboard or logger, read-only
``router``          the Zenoh router (its certificate is what clients verify)
==================  ==============================================================

A credentials directory holds ``ca.pem`` and ``ca.key`` (the CA; keep ``ca.key`` off the
field hosts) and ``<node>.pem`` / ``<node>.key`` per node. Private keys are written with mode
0600 and never printed. Keys are EC P-256; certificates name ``localhost`` and ``127.0.0.1``
and any further host names or addresses given, and are good for both ends of a TLS link.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = [
    "CA_CERT",
    "CA_KEY",
    "CertError",
    "CertInfo",
    "Credentials",
    "cert_info",
    "check_node_credentials",
    "init_ca",
    "issue",
    "node_files",
    "validate_node_name",
]

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
_NODE_RE = re.compile(r"^(gcs|tracker|router|vehicle-(?P<sysid>[1-9][0-9]{0,2})"
                      r"|viewer-[a-z0-9][a-z0-9-]{0,30})$")
_DEFAULT_DAYS = 365
_MAX_DAYS = 3650


class CertError(ValueError):
    """Credentials that cannot be made, read or trusted; the message names the file and the rule."""


@dataclass(frozen=True)
class CertInfo:
    """What a certificate says of itself.

    Attributes
    ----------
    path : Path
        The PEM file.
    common_name : str
        Subject CN (the node name, or the CA's name).
    issuer : str
        Issuer CN.
    not_before, not_after : datetime
        Validity window (UTC).
    fingerprint : str
        SHA-256 of the DER certificate, first 16 hex digits.
    """

    path: Path
    common_name: str
    issuer: str
    not_before: dt.datetime
    not_after: dt.datetime
    fingerprint: str

    def expired(self, now: dt.datetime | None = None) -> bool:
        """Whether ``now`` (UTC; default the current time) is outside the validity window."""
        now = now or dt.datetime.now(dt.UTC)
        return not (self.not_before <= now <= self.not_after)


@dataclass(frozen=True)
class Credentials:
    """A node's TLS files: the fleet CA, its certificate and its private key."""

    ca: Path
    cert: Path
    key: Path


def validate_node_name(node: str) -> str:
    """Return ``node`` if it is a node name of the fleet, else raise ``CertError`` listing the forms."""
    m = _NODE_RE.fullmatch(node)
    if m is None or (m.group("sysid") is not None and not 1 <= int(m.group("sysid")) <= 255):
        raise CertError(f"node name {node!r}: expected gcs, tracker, router, vehicle-<sysid 1..255> "
                        "or viewer-<lowercase name>")
    return node


def node_files(directory: str | Path, node: str) -> Credentials:
    """The paths of ``node``'s credentials in ``directory`` (they need not exist)."""
    d = Path(directory)
    return Credentials(ca=d / CA_CERT, cert=d / f"{node}.pem", key=d / f"{node}.key")


def _write(path: Path, data: bytes, *, private: bool, force: bool) -> None:
    if path.exists() and not force:
        raise CertError(f"{path}: exists; pass force to replace it")
    # O_EXCL after an explicit unlink: the key is never readable by others, not even for an instant.
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _days(days: int) -> int:
    if not (isinstance(days, int) and 1 <= days <= _MAX_DAYS):
        raise CertError(f"days = {days!r}: expected an integer in [1, {_MAX_DAYS}]")
    return days


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def init_ca(directory: str | Path, *, fleet: str = "radswarm", days: int = _DEFAULT_DAYS,
            force: bool = False, now: dt.datetime | None = None) -> CertInfo:
    """Make a fleet CA in ``directory`` (created 0700 if missing): ``ca.pem`` and ``ca.key`` (0600).

    Parameters
    ----------
    directory : str or Path
        Where the credentials live.
    fleet : str
        Put in the CA's common name (``<fleet> fleet CA``).
    days : int
        Validity, 1..3650 days from ``now``.
    force : bool
        Replace an existing CA (every certificate it issued stops being trusted).
    now : datetime, optional
        Start of validity (UTC); tests use it to make expired credentials.
    """
    d = Path(directory)
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    start = now or dt.datetime.now(dt.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{fleet} fleet CA")])
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start - dt.timedelta(minutes=5))
            .not_valid_after(start + dt.timedelta(days=_days(days)))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write(d / CA_KEY, _key_pem(key), private=True, force=force)
    _write(d / CA_CERT, cert.public_bytes(serialization.Encoding.PEM), private=False, force=force)
    return cert_info(d / CA_CERT)


def _load_ca(d: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        ca = x509.load_pem_x509_certificate((d / CA_CERT).read_bytes())
        key = serialization.load_pem_private_key((d / CA_KEY).read_bytes(), password=None)
    except FileNotFoundError as exc:
        raise CertError(f"{exc.filename}: missing; make the fleet CA first (gcs certs init {d})") from None
    except ValueError as exc:
        raise CertError(f"{d}: the fleet CA does not load: {exc}") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertError(f"{d / CA_KEY}: not an EC private key")
    return ca, key


def issue(directory: str | Path, node: str, *, hosts: tuple[str, ...] = (), days: int = _DEFAULT_DAYS,
          force: bool = False, now: dt.datetime | None = None) -> CertInfo:
    """Issue ``node``'s certificate and key (0600) from the fleet CA in ``directory``.

    Parameters
    ----------
    directory : str or Path
        The credentials directory holding ``ca.pem`` and ``ca.key``.
    node : str
        The node name (module docstring); it becomes the certificate's common name.
    hosts : tuple of str
        Host names or IP addresses the node is reached at, beyond ``localhost`` and
        ``127.0.0.1`` (a router on a field host needs its own).
    days : int
        Validity, 1..3650 days from ``now`` (never beyond the CA's own).
    force : bool
        Replace existing files of this node.
    now : datetime, optional
        Start of validity (UTC).
    """
    d = Path(directory)
    validate_node_name(node)
    ca, ca_key = _load_ca(d)
    start = now or dt.datetime.now(dt.UTC)
    end = min(start + dt.timedelta(days=_days(days)), ca.not_valid_after_utc)
    names: list[x509.GeneralName] = [x509.DNSName("localhost"),
                                     x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?$", h):
                raise CertError(f"host {h!r}: neither an IP address nor a host name") from None
            names.append(x509.DNSName(h))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, node)]))
            .issuer_name(ca.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start - dt.timedelta(minutes=5)).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    files = node_files(d, node)
    _write(files.key, _key_pem(key), private=True, force=force)
    _write(files.cert, cert.public_bytes(serialization.Encoding.PEM), private=False, force=force)
    return cert_info(files.cert)


def _cn(name: x509.Name) -> str:
    attrs = name.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def _spki(public_key: object) -> bytes:
    return public_key.public_bytes(serialization.Encoding.DER,  # type: ignore[attr-defined]
                                   serialization.PublicFormat.SubjectPublicKeyInfo)


def cert_info(path: str | Path) -> CertInfo:
    """Read a PEM certificate; ``CertError`` naming the file if it is missing or not one."""
    p = Path(path)
    try:
        cert = x509.load_pem_x509_certificate(p.read_bytes())
    except FileNotFoundError:
        raise CertError(f"{p}: missing") from None
    except ValueError as exc:
        raise CertError(f"{p}: not a PEM certificate ({exc})") from None
    return CertInfo(path=p, common_name=_cn(cert.subject), issuer=_cn(cert.issuer),
                    not_before=cert.not_valid_before_utc, not_after=cert.not_valid_after_utc,
                    fingerprint=cert.fingerprint(hashes.SHA256()).hex()[:16])


def check_node_credentials(creds: Credentials, *, now: dt.datetime | None = None) -> CertInfo:
    """Check a node's credentials before they are used; return the node certificate's info.

    Raises ``CertError`` naming the file when a file is missing or unreadable, a certificate
    is outside its validity window, the node certificate is not signed by the CA, or the key
    is not the certificate's. A private key's permissions wider than 0600 are an error too.
    """
    ca = cert_info(creds.ca)
    info = cert_info(creds.cert)
    for c in (ca, info):
        if c.expired(now):
            raise CertError(f"{c.path}: valid {c.not_before:%Y-%m-%d %H:%M} to {c.not_after:%Y-%m-%d %H:%M} "
                            "UTC, not now")
    ca_cert = x509.load_pem_x509_certificate(creds.ca.read_bytes())
    cert = x509.load_pem_x509_certificate(creds.cert.read_bytes())
    try:
        cert.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        raise CertError(f"{creds.cert}: not issued by the fleet CA {creds.ca}") from None
    try:
        mode = creds.key.stat().st_mode & 0o777
        key = serialization.load_pem_private_key(creds.key.read_bytes(), password=None)
    except FileNotFoundError:
        raise CertError(f"{creds.key}: missing") from None
    except ValueError:
        raise CertError(f"{creds.key}: not a PEM private key") from None
    if mode & 0o077:
        raise CertError(f"{creds.key}: mode {mode:04o}; a private key must be readable by its owner only "
                        f"(chmod 600 {creds.key})")
    if _spki(key.public_key()) != _spki(cert.public_key()):
        raise CertError(f"{creds.key}: not the private key of {creds.cert}")
    return info
