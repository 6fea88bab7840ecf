"""`fleet keys`: a fleet's key material, generated with the `cryptography` package.

One certificate authority per fleet signs one certificate per identity (the router, each robot
of the config, the operator, the tools), each named by its common name; passwords for zenoh's
user/password authentication and the router's dictionary of them; and a MAVLink 2 signing key.
Files holding a secret are written with mode 0600; certificates are public.

Layout of the directory (`[security] dir`):
    ca.pem, ca.key                    the fleet's CA (keep ca.key offline once keys are issued)
    <identity>.pem, <identity>.key    a certificate and its private key, per identity
    <identity>.password               the identity's zenoh password
    users.txt                         the router's dictionary: one `user:password` a line
    mavlink.key                       64 hex digits, the MAVLink 2 signing key
    commander.key, commander.pub      the Ed25519 key that signs formation commands: deploy the
                                      private key only with the operator and the leader
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fleet.config import FleetConfig
from fleet.runtime.authority import COMMANDER_KEY, COMMANDER_PUB
from fleet.runtime.zenoh_session import ROUTER, fleet_identities

VALIDITY_DAYS = 825
SECRET_MODE = 0o600


def router_names(config: FleetConfig) -> list[str]:
    """Names a router certificate must carry: loopback, and every host of a router endpoint of
    the config (`[zenoh] router`, `connect`, `listen`, `routers`), so that clients and other
    routers can verify it by the address they dial."""
    names = ["localhost", "127.0.0.1", "::1"]
    for endpoint in config.zenoh.all_endpoints():
        _, _, address = endpoint.partition("/")
        host = address.split("#")[0].rpartition(":")[0].strip("[]")
        if host and host not in names:
            names.append(host)
    return names


def _write(path: Path, data: bytes, secret: bool) -> None:
    if secret:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, SECRET_MODE)
        with os.fdopen(fd, "wb") as out:
            out.write(data)
        os.chmod(path, SECRET_MODE)  # in case the file existed with a looser mode
    else:
        path.write_bytes(data)


_PKCS8 = (serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(*_PKCS8)


def _subject_alt_names(names: Iterable[str]) -> x509.SubjectAlternativeName:
    entries: list[x509.GeneralName] = []
    for name in names:
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            entries.append(x509.DNSName(name))
    return x509.SubjectAlternativeName(entries)


def _name(common_name: str, fleet: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"fleet {fleet}"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def make_ca(fleet: str, now: datetime.datetime) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"fleet {fleet} CA", fleet)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALIDITY_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    common_name: str,
    names: Iterable[str],
    fleet: str,
    now: datetime.datetime,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A leaf certificate for both TLS roles: routers dial each other, clients present theirs."""
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name, fleet))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALIDITY_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(True, False, True, False, False, False, False, False, False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .add_extension(_subject_alt_names(names), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


@dataclass
class Written:
    """What `generate` wrote: every file, and the identities it issued credentials to."""

    files: list[Path] = field(default_factory=list)
    identities: list[str] = field(default_factory=list)


def generate(config: FleetConfig, out: Path, extra_router_names: Iterable[str] = ()) -> Written:
    """Write a fresh CA, a certificate, key and password per identity, the router's user
    dictionary and a MAVLink signing key into `out`; returns what was written."""
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    now = datetime.datetime.now(datetime.UTC)
    fleet = config.fleet.name
    ca_key, ca_cert = make_ca(fleet, now)
    written = Written(files=[out / "ca.pem", out / "ca.key"])
    _write(written.files[0], ca_cert.public_bytes(serialization.Encoding.PEM), secret=False)
    _write(written.files[1], _key_pem(ca_key), secret=True)
    users = []
    for identity in fleet_identities(config):
        names = [*router_names(config), *extra_router_names] if identity == ROUTER else [identity]
        key, cert = issue(ca_key, ca_cert, identity, names, fleet, now)
        password = secrets.token_hex(16)
        users.append(f"{identity}:{password}\n")
        for suffix, data, secret in [
            ("pem", cert.public_bytes(serialization.Encoding.PEM), False),
            ("key", _key_pem(key), True),
            ("password", password.encode() + b"\n", True),
        ]:
            path = out / f"{identity}.{suffix}"
            _write(path, data, secret)
            written.files.append(path)
        written.identities.append(identity)
    commander = Ed25519PrivateKey.generate()
    public = commander.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    for name, data, secret in [
        ("users.txt", "".join(users).encode(), True),
        ("mavlink.key", secrets.token_hex(32).encode() + b"\n", True),
        (COMMANDER_KEY, commander.private_bytes(*_PKCS8), True),
        (COMMANDER_PUB, public, False),
    ]:
        _write(out / name, data, secret)
        written.files.append(out / name)
    return written
