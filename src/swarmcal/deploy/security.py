"""Only the team talks to the team: team CA and robot certificates, the roster, Zenoh access control.

* :func:`init_ca` / :func:`issue_robot` make a team CA and robot certificates (common
  name = robot id) with the ``cryptography`` package; every Zenoh link is then mutual
  TLS against that CA (:func:`robot_tls`).
* A :class:`Roster` names the team's robots (optionally pinning each certificate's
  SHA-256 fingerprint); a robot ignores senders that are not on it.
* :func:`access_control` is a robot's Zenoh ``access_control`` config: default deny; a
  peer whose certificate common name is ``X`` may only put on
  ``swarmcal/<team>/<me>/from/X``, only subscribe to its own inbox and only declare its own
  presence tokens, so an authenticated robot cannot publish under another robot's prefix nor
  announce (or withdraw) another robot's presence.
"""

from __future__ import annotations

import datetime
import hashlib
import ipaddress
import json
import os
import ssl
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmcal.deploy.messages import check_robot_id
from swarmcal.deploy.transport import KEY_PREFIX, TLSConfig

CRYPTOGRAPHY_MISSING = "making keys needs the 'cryptography' package: pip install cryptography"
CA_DAYS = 3650
ROBOT_DAYS = 365
LOOPBACK_HOSTS = ("localhost", "127.0.0.1")
#: the presence tokens a robot declares, ``swarmcal/<team>/<what>/<id>`` (:mod:`swarmcal.deploy.process`)
PRESENCE = ("alive", "done")


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as e:
        raise ImportError(CRYPTOGRAPHY_MISSING) from e
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write a new file with ``mode`` (FileExistsError rather than overwrite a key or certificate)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key: Any) -> bytes:
    _, _, serialization, *_ = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def init_ca(directory: Path, team: str, days: int = CA_DAYS) -> Path:
    """Create the team CA in ``directory``: ``ca.key`` (0600) and the self-signed ``ca.pem``; its path."""
    x509, hashes, serialization, ec, _, NameOID = _crypto()
    check_robot_id(team)
    directory = Path(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, team),
                      x509.NameAttribute(NameOID.COMMON_NAME, f"swarmcal team {team} CA")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write(directory / "ca.key", _key_pem(key), 0o600)
    _write(directory / "ca.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return directory / "ca.pem"


def issue_robot(directory: Path, robot_id: str, hosts: Sequence[str] = (), days: int = ROBOT_DAYS) -> Path:
    """Issue ``<robot_id>.key`` (0600) and ``<robot_id>.pem`` signed by the CA in ``directory``; the cert's path.

    Common name = ``robot_id``; subject alternative names: localhost, 127.0.0.1 and ``hosts``
    (IP addresses or DNS names the robot listens on).
    """
    x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID = _crypto()
    check_robot_id(robot_id)
    directory = Path(directory)
    ca_key = serialization.load_pem_private_key((directory / "ca.key").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
    team = ca.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)
    key = ec.generate_private_key(ec.SECP256R1())
    san = []
    for h in dict.fromkeys([*LOOPBACK_HOSTS, *hosts]):
        try:
            san.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            san.append(x509.DNSName(h))
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([*team, x509.NameAttribute(NameOID.COMMON_NAME, robot_id)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write(directory / f"{robot_id}.key", _key_pem(key), 0o600)
    _write(directory / f"{robot_id}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return directory / f"{robot_id}.pem"


def fingerprint(cert: Path) -> str:
    """SHA-256 of the certificate's DER encoding, lowercase hex."""
    return hashlib.sha256(ssl.PEM_cert_to_DER_cert(Path(cert).read_text())).hexdigest()


def robot_tls(directory: Path, robot_id: str) -> TLSConfig:
    """Mutual-TLS config of ``robot_id`` from a key folder (``ca.pem``, ``<id>.pem``, ``<id>.key``)."""
    directory = Path(directory)
    paths = [directory / n for n in ("ca.pem", f"{robot_id}.pem", f"{robot_id}.key")]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise ValueError(f"missing {', '.join(missing)}: run 'swarmcal keys init' / 'swarmcal keys issue {robot_id}'")
    return TLSConfig(*(str(p) for p in paths), mutual=True)


@dataclass
class Roster:
    """The team: robot ids and, optionally, each certificate's pinned SHA-256 fingerprint (None: not pinned)."""

    team: str
    robots: dict[str, str | None] = field(default_factory=dict)

    def check_certificate(self, robot_id: str, cert: Path) -> None:
        """ValueError unless ``robot_id`` is on the roster and ``cert`` matches its pin (if any)."""
        if robot_id not in self.robots:
            raise ValueError(f"robot {robot_id!r} is not on the roster of team {self.team!r}")
        pin = self.robots[robot_id]
        if pin is not None and fingerprint(cert) != pin:
            raise ValueError(f"certificate {cert} is not the one pinned for {robot_id!r} in the roster")


def make_roster(team: str, robots: Iterable[str], tls_dir: Path | None = None) -> Roster:
    """A roster of ``robots``, with the fingerprints of their certificates in ``tls_dir`` if given."""
    return Roster(check_robot_id(team), {check_robot_id(r): fingerprint(Path(robot_tls(tls_dir, r).certificate))
                                         if tls_dir else None for r in robots})


def write_roster(roster: Roster, path: Path) -> None:
    """Write ``roster`` as JSON: ``{"team": ..., "robots": [{"id": ..., "sha256": ... | null}]}``."""
    robots = [{"id": r, "sha256": pin} for r, pin in roster.robots.items()]
    Path(path).write_text(json.dumps({"team": roster.team, "robots": robots}, indent=2) + "\n")


def read_roster(path: Path) -> Roster:
    """Read a roster written by :func:`write_roster` (ValueError if malformed)."""
    try:
        data = json.loads(Path(path).read_text())
        roster = Roster(check_robot_id(data["team"]),
                        {check_robot_id(r["id"]): r.get("sha256") for r in data["robots"]})
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read roster {path}: {e}") from e
    return roster


def secure_link(directory: Path, team: str, robot_id: str, roster: Iterable[str]) -> tuple[TLSConfig, dict[str, Any]]:
    """What a robot opens its link with under ``--tls``: its mutual-TLS config from the key folder
    (:func:`robot_tls`) and the Zenoh config entries of its access control (:func:`access_control`)."""
    return robot_tls(directory, robot_id), {"access_control": access_control(team, robot_id, roster)}


def access_control(team: str, robot_id: str, roster: Iterable[str]) -> dict[str, Any]:
    """Zenoh ``access_control`` of ``robot_id``: default deny; each roster peer, identified by its
    certificate common name, may put only on ``swarmcal/<team>/<robot_id>/from/<its id>``,
    subscribe only to its own inbox, serve / query estimates, declare only its own presence
    tokens (``swarmcal/<team>/alive/<its id>``, ``.../done/<its id>``) and watch everyone's."""
    base = f"{KEY_PREFIX}/{team}"
    presence = [f"{base}/{what}/*" for what in PRESENCE]
    watch = ["declare_liveliness_subscriber", "liveliness_query"]

    def rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
        return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}

    rules = [
        rule("out-put", "egress", ["put"], [f"{base}/*/from/{robot_id}"]),
        rule("out-subscriber", "egress", ["declare_subscriber"], [f"{base}/{robot_id}/from/*"]),
        rule("out-queryable", "egress", ["declare_queryable", "reply"], [f"{base}/{robot_id}/estimate"]),
        rule("out-query", "egress", ["query"], [f"{base}/*/estimate"]),
        rule("in-query", "ingress", ["query"], [f"{base}/{robot_id}/estimate"]),
        rule("in-reply", "ingress", ["reply"], [f"{base}/*/estimate"]),
        rule("out-token", "egress", ["liveliness_token"], [f"{base}/{what}/{robot_id}" for what in PRESENCE]),
        rule("out-watch", "egress", watch, presence),
        rule("in-watch", "ingress", watch, presence),
    ]
    subjects, policies = [], []
    for peer in dict.fromkeys(check_robot_id(r) for r in roster):
        if peer == robot_id:
            continue
        rules += [rule(f"in-put-{peer}", "ingress", ["put"], [f"{base}/{robot_id}/from/{peer}"]),
                  rule(f"in-subscriber-{peer}", "ingress", ["declare_subscriber"], [f"{base}/{peer}/from/*"]),
                  rule(f"in-queryable-{peer}", "ingress", ["declare_queryable"], [f"{base}/{peer}/estimate"]),
                  rule(f"in-token-{peer}", "ingress", ["liveliness_token"], [f"{base}/{what}/{peer}" for what in PRESENCE])]
        subjects.append({"id": peer, "cert_common_names": [peer]})
        policies.append({"id": f"team-{peer}", "subjects": [peer],
                         "rules": ["out-put", "out-subscriber", "out-queryable", "out-query", "in-query", "in-reply",
                                   "out-token", "out-watch", "in-watch", f"in-put-{peer}", f"in-subscriber-{peer}",
                                   f"in-queryable-{peer}", f"in-token-{peer}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
