"""Development PKI for the remote profile: a CA, the router's certificate and one client
certificate per identity (robot, GPU host), plus usrpwd passwords and the router's dictionary.

Identities are the certificates' common names; the router's access control names them in
`cert_common_names` (and the same names as usernames). ECDSA P-256 keys in PKCS#8 PEM, which
Zenoh's rustls TLS link accepts. For production, issue these from your own CA instead.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


@dataclass(frozen=True)
class CertSpec:
    out: Path
    router_ips: tuple[str, ...] = ("127.0.0.1",)
    router_dns: tuple[str, ...] = ("localhost",)
    clients: tuple[str, ...] = ("robot-aloha0", "gpu")
    # file stem of each client identity (deployment files refer to robot.pem, gpu.pem)
    stems: tuple[str, ...] = ("robot", "gpu")
    days: int = 365

    def __post_init__(self) -> None:
        if len(self.clients) != len(self.stems):
            raise ValueError("one file stem per client identity")
        for ip in self.router_ips:
            ipaddress.ip_address(ip)  # raises ValueError with the bad address


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "tether development"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    _write_secret(path, pem)


def _write_secret(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _cert(subject: str, pub, issuer: x509.Name, signer, days: int, *, ca: bool,
          sans: list[x509.GeneralName]) -> x509.Certificate:
    now = dt.datetime.now(dt.timezone.utc)
    b = (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(issuer)
         .public_key(pub).serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5))
         .not_valid_after(now + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None),
                        critical=True)
         .add_extension(x509.SubjectKeyIdentifier.from_public_key(pub), critical=False))
    if ca:
        b = b.add_extension(x509.KeyUsage(
            digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
            key_encipherment=False, data_encipherment=False, key_agreement=False,
            encipher_only=False, decipher_only=False), critical=True)
    else:
        b = (b.add_extension(x509.KeyUsage(
                digital_signature=True, key_cert_sign=False, crl_sign=False,
                content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=True, encipher_only=False, decipher_only=False), critical=True)
             .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                   ExtendedKeyUsageOID.CLIENT_AUTH]),
                            critical=False)
             .add_extension(x509.SubjectAlternativeName(sans), critical=False))
    return b.sign(signer, hashes.SHA256())


def _pem(c: x509.Certificate) -> bytes:
    return c.public_bytes(serialization.Encoding.PEM)


def create(spec: CertSpec) -> list[Path]:
    """Write ca.pem/ca.key, router.pem/.key, <stem>.pem/.key/.password, users.txt."""
    out = spec.out
    out.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("tether development CA")
    ca = _cert("tether development CA", ca_key.public_key(), ca_name, ca_key, spec.days,
               ca=True, sans=[])
    written = [out / "ca.pem", out / "ca.key"]
    (out / "ca.pem").write_bytes(_pem(ca))
    _write_key(ca_key, out / "ca.key")

    def leaf(cn: str, stem: str, sans: list[x509.GeneralName]) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _cert(cn, key.public_key(), ca_name, ca_key, spec.days, ca=False, sans=sans)
        (out / f"{stem}.pem").write_bytes(_pem(cert))
        _write_key(key, out / f"{stem}.key")
        written.extend([out / f"{stem}.pem", out / f"{stem}.key"])

    leaf("router", "router",
         [x509.IPAddress(ipaddress.ip_address(ip)) for ip in spec.router_ips]
         + [x509.DNSName(d) for d in spec.router_dns])
    users = []
    for cn, stem in zip(spec.clients, spec.stems):
        leaf(cn, stem, [x509.DNSName(cn)])
        password = secrets.token_urlsafe(24)
        _write_secret(out / f"{stem}.password", (password + "\n").encode())
        users.append(f"{cn}:{password}")
        written.append(out / f"{stem}.password")
    _write_secret(out / "users.txt", ("\n".join(users) + "\n").encode())
    written.append(out / "users.txt")
    return written
