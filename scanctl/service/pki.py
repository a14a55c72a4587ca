"""The lab's certificates: one CA, and a key and certificate per router, daemon, plant and user.

Made with the ``cryptography`` package (in-process, the same on every platform; no ``openssl``
binary or its version-dependent flags). Keys are ECDSA P-256 in PKCS#8 PEM (what Zenoh's
rustls reads), written ``0600``; certificates are X.509 v3 PEM. Every leaf certificate names its
holder in its subject common name (what Zenoh's access control matches, ``cert_common_names``),
may serve both ends of a TLS link (extended key usage server and client auth) and carries the
host names and addresses it may be reached at (subject alternative names, checked by a client
that connects to it: ``localhost`` and ``127.0.0.1`` always, plus ``hosts``).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = ["Authority", "DEFAULT_HOSTS", "new_authority", "load_authority", "issue"]

DEFAULT_HOSTS = ("localhost", "127.0.0.1")
CA_DAYS = 3650
LEAF_DAYS = 825  # the longest leaf lifetime browsers still accept; a lab re-issues with `lab init`


@dataclass(frozen=True)
class Authority:
    """A CA: its key and certificate, and where the certificate is."""

    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate
    cert_path: Path


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "scanctl lab"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def _write_cert(cert: x509.Certificate, path: Path) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _builder(subject: x509.Name, issuer: x509.Name, public_key, days: int) -> x509.CertificateBuilder:
    now = dt.datetime.now(dt.UTC)
    return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days)))


def new_authority(folder: Path, cn: str = "scanctl lab CA") -> Authority:
    """A new CA: ``ca.key`` (keep it off the lab network) and ``ca.crt`` in ``folder``.

    Parameters
    ----------
    folder : where to write them.
    cn : the CA's common name.
    """
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (_builder(_name(cn), _name(cn), key.public_key(), CA_DAYS)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_key(key, folder / "ca.key")
    _write_cert(cert, folder / "ca.crt")
    return Authority(key, cert, folder / "ca.crt")


def load_authority(folder: Path) -> Authority:
    """The CA already in ``folder`` (``ca.key``, ``ca.crt``)."""
    key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), password=None)
    cert = x509.load_pem_x509_certificate((folder / "ca.crt").read_bytes())
    return Authority(key, cert, folder / "ca.crt")


def _san(hosts: tuple[str, ...]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def issue(ca: Authority, cn: str, folder: Path, hosts: tuple[str, ...] = ()) -> tuple[Path, Path]:
    """A key and a certificate for ``cn`` signed by ``ca``: ``(<cn>.key, <cn>.crt)`` in ``folder``.

    Parameters
    ----------
    ca : the lab's CA.
    cn : the holder's common name (what the access control rules name).
    folder : where to write them.
    hosts : host names or addresses it is reached at, besides ``localhost`` and ``127.0.0.1``.
    """
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (_builder(_name(cn), ca.cert.subject, key.public_key(), LEAF_DAYS)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(_san((*DEFAULT_HOSTS, *hosts)), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()),
                           critical=False)
            .sign(ca.key, hashes.SHA256()))
    key_path, cert_path = folder / f"{cn}.key", folder / f"{cn}.crt"
    _write_key(key, key_path)
    _write_cert(cert, cert_path)
    return key_path, cert_path
