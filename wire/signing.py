"""Messages bound to their sender (issue 15, item 2): signed with the sender's certificate key.

Access control (wire.access) decides at the hub who may put on a key. This is the check above Zenoh:
a receiver refuses an ack that storage did not sign, or weights the learner did not sign, even when
they come from a process that reached the bus, or through a hub that lets everything pass; storage
learns who wrote each episode and NES record (the signer's role) and records it.

With certificates, wire.bus signs what a process sends on the signed key families (acks, policy,
episodes, and the `nes/record` request: see `SIGNED_KINDS`, `is_signed_key`) through `put_data`,
`declare_data_publisher`, `reply_latest` and `get_signed`. The signature rides in the Zenoh attachment
(of the put, the reply or the query), so the payload's format is unchanged, and a receiver that does
not check just ignores it:

    attachment = b"FWS1" | certificate length (u16, big-endian) | certificate (DER) | signature (DER)
    signed     = b"flywheel-sender/1\\0" | key expression (UTF-8) | b"\\0" | SHA-256(payload)

The signature is ECDSA P-256 with SHA-256, made with the key of the certificate that `flywheel certs`
issued the sender. A receiver accepts it when that certificate was signed by the receiver's own CA, is
valid now, and names the role expected (CN = `storage` for acks, `learner` for weights; storage takes
`actor` or `teleop` for episode data and the recording roles of wire.access for `nes/record`), and the
signature covers this key and this payload. A certificate made for one process (`flywheel certs --ids
actor:actor-1`) also names that process in its subject's UID (`Sender.identity`): storage takes episode
data signed with it only under that actor id. Signing the key binds an ack to its actor and episode
(`acks/<actor>/<episode>`), weights to their policy name, a batch to its episode and index.
"""

from __future__ import annotations

import datetime
import hashlib
import struct
from dataclasses import dataclass

MAGIC = b"FWS1"
CONTEXT = b"flywheel-sender/1\x00"
SIGNED_KINDS = ("acks", "policy", "episodes")
"""Key families (the segment after `flywheel/<ns>/`) whose messages are signed: storage's acks, the
learner's weights and its latest-weights replies, actors' episode data."""
SIGNED_REQUESTS = ("nes/record",)
"""Keys (after `flywheel/<ns>/`) whose query payloads are signed: requests that write NES records."""
MAX_CERTIFICATE_BYTES = 4096


def is_signed_key(key: str) -> bool:
    """Whether `key` is in a signed family (`flywheel/<ns>/acks/...`, `.../policy/...`, `.../episodes/...`)
    or is a signed request (`flywheel/<ns>/nes/record`)."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != "flywheel":
        return False
    return parts[2].split("/", 1)[0] in SIGNED_KINDS and "/" in parts[2] or parts[2] in SIGNED_REQUESTS


@dataclass(frozen=True)
class Sender:
    """Who signed a message: the role its certificate names, and that certificate (SHA-256 of its DER)."""

    role: str
    certificate_sha256: str = ""
    identity: str = ""
    """The one process the certificate is for (its subject's UID, `flywheel certs --ids actor:actor-1`), or ""
    for a role-wide certificate, which any process of the role may hold."""


UNVERIFIED = Sender("unverified")
"""The sender of every message to a process without certificates: nothing can be checked."""


def signed_bytes(key: str, payload: bytes) -> bytes:
    return CONTEXT + str(key).encode() + b"\x00" + hashlib.sha256(payload).digest()


class Signer:
    """Signs with one process's certificate key (the files of `BusConfig.tls_cert` / `tls_key`)."""

    def __init__(self, cert_path: str, key_path: str) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        with open(cert_path, "rb") as f:
            self._cert_der = x509.load_pem_x509_certificate(f.read()).public_bytes(serialization.Encoding.DER)
        with open(key_path, "rb") as f:
            self._key = serialization.load_pem_private_key(f.read(), password=None)
        if len(self._cert_der) > MAX_CERTIFICATE_BYTES:
            raise ValueError(f"{cert_path}: a certificate over {MAX_CERTIFICATE_BYTES} bytes")

    def attachment(self, key: str, payload: bytes) -> bytes:
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec

        signature = self._key.sign(signed_bytes(key, payload), ec.ECDSA(hashes.SHA256()))
        return MAGIC + struct.pack(">H", len(self._cert_der)) + self._cert_der + signature


class SenderCheck:
    """Checks a signed message against one CA (the file of `BusConfig.tls_ca`)."""

    def __init__(self, ca_path: str) -> None:
        from cryptography import x509

        with open(ca_path, "rb") as f:
            self._ca = x509.load_pem_x509_certificate(f.read())
        self._certificates: dict[bytes, tuple[object, str | None]] = {}
        """certificate DER -> (certificate, why the CA does not vouch for it or None): a few senders, checked once."""

    def _certificate(self, der: bytes):
        known = self._certificates.get(der)
        if known is not None:
            return known
        from cryptography import x509

        try:
            cert = x509.load_der_x509_certificate(der)
            cert.verify_directly_issued_by(self._ca)
            known = (cert, None)
        except Exception as e:  # malformed, another CA, a bad signature: all the same to the receiver
            known = (None, f"certificate not issued by this cluster's CA ({type(e).__name__})")
        if len(self._certificates) >= 64:  # bounded: a flood of made-up certificates must not grow it
            self._certificates.clear()
        self._certificates[der] = known
        return known

    def problem(self, key: str, payload: bytes, attachment: bytes | None, role: str) -> str | None:
        """Why this message is not `role`'s, signed for this key and payload; None when it is."""
        sender = self.sender(key, payload, attachment)
        if isinstance(sender, str):
            return sender
        return None if sender.role == role else f"signed by {sender.role}, not {role}"

    def sender(self, key: str, payload: bytes, attachment: bytes | None) -> Sender | str:
        """Who signed this message for this key and payload, or why no one of this cluster did."""
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        if not attachment:
            return "not signed"
        if attachment[:4] != MAGIC or len(attachment) < 6:
            return "not a Flywheel signature"
        (length,) = struct.unpack(">H", attachment[4:6])
        der, signature = attachment[6:6 + length], attachment[6 + length:]
        if length > MAX_CERTIFICATE_BYTES or len(der) != length or not signature:
            return "a truncated signature"
        cert, why = self._certificate(der)
        if cert is None:
            return why
        now = datetime.datetime.now(datetime.timezone.utc)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            return "certificate expired or not yet valid"
        names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
        if len(names) != 1 or not isinstance(names[0], str):
            return f"signed by {', '.join(map(str, names)) or 'no role'}, not one role"
        identities = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.USER_ID)]
        if len(identities) > 1 or not all(isinstance(i, str) and i for i in identities):
            return f"a certificate naming {len(identities)} identities, not one or none"
        public_key = cert.public_key()
        if not isinstance(public_key, ec.EllipticCurvePublicKey):
            return "not an ECDSA certificate"
        try:
            public_key.verify(signature, signed_bytes(key, payload), ec.ECDSA(hashes.SHA256()))
        except InvalidSignature:
            return "signature does not match this key and payload"
        return Sender(names[0], hashlib.sha256(der).hexdigest(), identities[0] if identities else "")
