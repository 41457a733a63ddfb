"""`flywheel certs`: a cluster's certificate authority and one certificate + key per role and host.

    flywheel certs --out certs --hosts storage1 10.0.0.7 localhost

writes

    certs/ca.pem  certs/ca.key               the CA (keep ca.key off the cluster's hosts)
    certs/<host>/ca.pem                      the CA certificate every process trusts
    certs/<host>/<role>.pem, <role>.key      one per role (storage, learner, actor, reward, teleop, reader)
    certs/<host>/<role>@<id>.pem, .key       with --ids actor:actor-1 ...: one per actor or teleop process

so `certs/<host>/` is what one copies to that host. A certificate's subject common name is its role
(`CN=actor`): Zenoh's access control matches remote processes by `cert_common_names`, so the CN is what
the rules in `wire.access` name. Its subject alternative names are the host's name or address
(`localhost` also gets 127.0.0.1 and ::1), which a client checks when it connects to a listener
(`verify_name_on_connect`). Every leaf is both a TLS server and a client: a process listens and
connects with the same identity. Keys are ECDSA P-256 in PKCS#8 PEM, written with mode 0600.

A process certificate (`--ids ROLE:ID`, for the roles that put episode data under their own id: actor and
teleop) has the same CN (the role, so the access control rules apply to it as to the role's) and also
names the process in the subject's UID: storage then takes episode data it signs only under that id
(`wire.signing.Sender.identity`), so one actor cannot put episodes under another's name.

An existing `ca.pem` + `ca.key` in the output folder is reused, so hosts and roles can be added later
without re-issuing the rest.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import sys
from pathlib import Path

from wire.access import ROLES, roles_allowed
from wire.messages import IDENTIFIER_RE

CA_NAME = "Flywheel cluster CA"
LOCALHOST_ADDRESSES = ("127.0.0.1", "::1")


def _x509():
    from cryptography import x509  # imported when certificates are made: the rest of `flywheel` works without it

    return x509


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    os.chmod(path, 0o600)  # an existing file keeps its mode through O_TRUNC


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


IDENTITY_ROLES = roles_allowed("episodes")
"""The roles whose processes can hold a certificate of their own (`--ids`): those that put episode data,
under keys that name the process (`episodes/<actor id>/...`)."""


def _name(common_name: str, unit: str, identity: str = ""):
    x509 = _x509()
    from cryptography.x509.oid import NameOID

    attributes = [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "Flywheel"),
                  x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, unit),
                  x509.NameAttribute(NameOID.COMMON_NAME, common_name)]
    if identity:
        attributes.append(x509.NameAttribute(NameOID.USER_ID, identity))
    return x509.Name(attributes)


def parse_identity(text: str) -> tuple[str, str]:
    """`actor:actor-1` -> ("actor", "actor-1"), or ValueError saying what is wrong."""
    role, sep, identity = str(text).partition(":")
    if not sep or role not in IDENTITY_ROLES:
        raise ValueError(f"{text!r}: give ROLE:ID with ROLE one of {', '.join(IDENTITY_ROLES)} (e.g. actor:actor-1)")
    if not IDENTIFIER_RE.match(identity):
        raise ValueError(f"{text!r}: the id must match {IDENTIFIER_RE.pattern}, as an actor id does")
    return role, identity


def identity_file(role: str, identity: str) -> str:
    """The file stem of a process certificate in a host's folder: `actor@actor-1` (.pem, .key)."""
    return f"{role}@{identity}"


def make_ca(days: int = 3650):
    """A self-signed CA certificate and its key."""
    x509 = _x509()
    from cryptography.hazmat.primitives import hashes

    key = _new_key()
    now = datetime.datetime.now(datetime.timezone.utc)
    name = _name(CA_NAME, "ca")
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def host_names(host: str) -> list:
    """The subject alternative names of a certificate for `host` (an address, a DNS name, or localhost)."""
    x509 = _x509()
    names = [host, *LOCALHOST_ADDRESSES] if host == "localhost" else [host]
    out = []
    for name in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            out.append(x509.DNSName(name))
    return out


def make_leaf(role: str, host: str, ca_cert, ca_key, days: int = 365, identity: str = ""):
    """A certificate for `role` on `host`, signed by the CA: CN=<role>, SAN = the host's names; with
    `identity`, for that one process (UID=<identity>)."""
    x509 = _x509()
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = _new_key()
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(role, f"role:{role}", identity)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(host_names(host)), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return cert, key


def load_or_make_ca(out: Path, days: int = 3650):
    """The CA in `out` (ca.pem + ca.key) if both exist, else a new one written there. Returns (cert, key, made)."""
    from cryptography.hazmat.primitives import serialization

    cert_path, key_path = out / "ca.pem", out / "ca.key"
    if cert_path.exists() and key_path.exists():
        cert = _x509().load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        return cert, key, False
    if cert_path.exists() or key_path.exists():
        raise ValueError(f"{out} holds only one of ca.pem and ca.key; move it away or restore the other")
    cert, key = make_ca(days)
    _write_key(key_path, key)
    _write_cert(cert_path, cert)
    return cert, key, True


def write_certs(out: Path, roles: tuple[str, ...] = ROLES, hosts: tuple[str, ...] = ("localhost",), *,
                days: int = 365, identities: tuple[str, ...] = ()) -> list[Path]:
    """The CA (made or reused) and, per host, ca.pem, <role>.pem/.key for every role and <role>@<id>.pem/.key
    for every `identities` entry ("actor:actor-1"). Returns the files written."""
    processes = [parse_identity(i) for i in identities]
    for role in roles:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r} (roles: {', '.join(ROLES)})")
    for host in hosts:
        if not host or "/" in host or host.startswith("."):
            raise ValueError(f"{host!r} is not a host name or address")
    out.mkdir(parents=True, exist_ok=True)
    ca_cert, ca_key, _ = load_or_make_ca(out)
    written = []
    for host in hosts:
        folder = out / host
        folder.mkdir(exist_ok=True)
        _write_cert(folder / "ca.pem", ca_cert)
        written.append(folder / "ca.pem")
        for role in roles:
            cert, key = make_leaf(role, host, ca_cert, ca_key, days)
            _write_key(folder / f"{role}.key", key)
            _write_cert(folder / f"{role}.pem", cert)
            written += [folder / f"{role}.pem", folder / f"{role}.key"]
        for role, identity in processes:
            cert, key = make_leaf(role, host, ca_cert, ca_key, days, identity)
            stem = identity_file(role, identity)
            _write_key(folder / f"{stem}.key", key)
            _write_cert(folder / f"{stem}.pem", cert)
            written += [folder / f"{stem}.pem", folder / f"{stem}.key"]
    return written


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("certs", help="make a cluster CA and one TLS certificate + key per role and host "
                                            "(docs/SECURITY.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (an existing CA there is reused)")
    p.add_argument("--roles", nargs="+", default=list(ROLES), metavar="ROLE",
                   help=f"roles to issue certificates for (default: {' '.join(ROLES)})")
    p.add_argument("--hosts", nargs="+", default=["localhost"], metavar="HOST",
                   help="host names or addresses, one folder and one set of certificates each (default: localhost, "
                        "valid for localhost, 127.0.0.1 and ::1)")
    p.add_argument("--ids", nargs="+", default=[], metavar="ROLE:ID",
                   help="also one certificate per process, e.g. actor:actor-0 actor:actor-1 teleop:teleop-0: storage "
                        "takes episode data signed with it only under that actor id (<role>@<id>.pem/.key)")
    p.add_argument("--days", type=int, default=365, help="validity of the role certificates in days (default 365)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    try:
        made = not (out / "ca.pem").exists()
        write_certs(out, tuple(args.roles), tuple(args.hosts), days=args.days, identities=tuple(args.ids))
    except ValueError as e:
        print(f"flywheel certs: {e}", file=sys.stderr)
        return 2
    print(f"flywheel certs: {'made' if made else 'reused'} the CA {out / 'ca.pem'} (its key {out / 'ca.key'} "
          "stays off the cluster's hosts)")
    for host in args.hosts:
        print(f"flywheel certs: {out / host}/: ca.pem and {', '.join(r + '.pem/.key' for r in args.roles)}"
              + "".join(f", {identity_file(*parse_identity(i))}.pem/.key" for i in args.ids))
    return 0
