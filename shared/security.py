"""Access control and encryption of the rig: certificates, the router's ACL, TLS session configs.

Zenoh's own mechanisms, nothing on top:

* **Certificates** (:func:`make_certs`): one CA and one key + certificate per identity of
  :data:`IDENTITIES` (``plant``, ``vision``, ``controller``, ``standby``, ``operator``, ``router``,
  ``tool``), ECDSA P-256, CN = the identity; the router's certificate names the hosts it listens on
  (:data:`ROUTER_HOSTS`) in its SAN, which the clients check (``verify_name_on_connect``).
* **Mutual TLS**: the router listens on ``tls/localhost:PORT`` only and demands a client
  certificate signed by the CA; a process without one cannot open a client session.
* **Access control** (:func:`acl_json`), on the router, default deny: every identity may declare
  subscribers and liveliness subscribers, query and ask for liveliness, and receive every put,
  reply, queryable and token; what an identity *sends in* is limited by the wiring table
  (:data:`shared.keys.WIRING`): a put (or delete) reaches the router only from the identity that
  the publisher column names as the publisher of that key (:func:`put_rights`), and a status
  queryable, a reply to a status query and a liveliness token only from the identity whose own
  ``<process>/status`` or ``<process>/alive`` key it is (:func:`presence_rights`), so no
  certificate can fake another process's ``alive`` or answer for its ``status``. The tools of
  :data:`shared.processes.TOOLS` share the ``tool`` identity.

The ACL acts only on the node that holds it: peers connect to each other directly and would
bypass it, so behind the router every process runs in ``mode: "client"``
(:func:`client_cfg_items`) and the router is the only listener.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared import keys
from shared.errors import ConfigError
from shared.processes import OPERATOR, SERVICES, TOOLS
from shared.session import make_config

IDENTITIES: tuple[str, ...] = (*SERVICES, OPERATOR, "router", "tool")
"""Certificate identities (the CN): the services (the two controllers among them), the operator
(``handover swap``), the router, and every tool."""

ROUTER_HOST = "localhost"
"""Host of the router's ``tls/`` endpoint; the clients check it against the router's SAN."""
ROUTER_HOSTS: tuple[str, ...] = (ROUTER_HOST, "127.0.0.1")
"""Subject alternative names of the router's certificate (DNS names and IP addresses)."""

CERT_VALID_DAYS = 30
"""Validity of the CA and of every certificate: the certificates of one rig, not a PKI."""
KEY_MODE = 0o600
CERT_MODE = 0o644

EVERYONE_MESSAGES: tuple[str, ...] = (
    "declare_subscriber",
    "query",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
"""What every identity may do on every key, in both directions (subscribe, query, ask liveliness)."""
PUT_MESSAGES: tuple[str, ...] = ("put", "delete")
"""What only the wiring table's publisher of a key may send to the router."""
QUERYABLE_MESSAGES: tuple[str, ...] = ("declare_queryable", "reply")
"""What only the owner of a ``status`` key may send to the router (its queryable, its answers)."""
TOKEN_MESSAGES: tuple[str, ...] = ("liveliness_token",)
"""What only the owner of an ``alive`` key may send to the router."""
DELIVERED_MESSAGES: tuple[str, ...] = (*PUT_MESSAGES, *QUERYABLE_MESSAGES, *TOKEN_MESSAGES)
"""What the router passes on to every identity (egress) once it has let it in."""


def identity_of(process: str) -> str:
    """The certificate identity of a wiring table process: a service and the operator are their own,
    a tool is ``tool``."""
    if process in SERVICES or process == OPERATOR:
        return process
    if process in TOOLS:
        return "tool"
    raise ConfigError(f"process {process!r} is neither a service {SERVICES} nor a tool {TOOLS}")


@dataclass(frozen=True)
class CertPaths:
    """Where :func:`make_certs` writes: ``ca.pem`` (+ ``ca.key``), ``<identity>.pem`` and ``<identity>.key``."""

    dir: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "dir", Path(self.dir))

    @property
    def ca(self) -> Path:
        return self.dir / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.dir / "ca.key"

    def cert(self, identity: str) -> Path:
        return self.dir / f"{_known(identity)}.pem"

    def key(self, identity: str) -> Path:
        return self.dir / f"{_known(identity)}.key"

    def all_files(self) -> tuple[Path, ...]:
        return (self.ca, self.ca_key, *(p for i in IDENTITIES for p in (self.cert(i), self.key(i))))

    def check(self) -> CertPaths:
        """Self if the CA certificate and every identity's key and certificate are there (the CA's key
        need not be: nothing at run time signs); ConfigError naming the missing ones and how to make them."""
        missing = [p.name for p in self.all_files() if p != self.ca_key and not p.is_file()]
        if missing:
            raise ConfigError(
                f"--certs {self.dir}: missing {', '.join(missing)}; make them with 'handover certs {self.dir}'"
            )
        return self


def _known(identity: str) -> str:
    if identity not in IDENTITIES:
        raise ConfigError(f"unknown identity {identity!r}; known: {', '.join(IDENTITIES)}")
    return identity


def make_certs(directory: Path | str, force: bool = False, valid_days: int = CERT_VALID_DAYS) -> CertPaths:
    """Make the CA and one key + certificate per identity in ``directory`` (created, mode 0700).

    Keys are PKCS#8 PEM, mode 0600; certificates PEM, mode 0644, signed by the CA, CN = identity,
    extended key usage client and server authentication; the router's also has the SAN
    :data:`ROUTER_HOSTS`. Refuses (ConfigError) to overwrite any existing file unless ``force``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    paths = CertPaths(Path(directory))
    if paths.dir.exists() and not paths.dir.is_dir():
        raise ConfigError(f"{paths.dir} exists and is not a directory")
    existing = [p.name for p in paths.all_files() if p.exists()]
    if existing and not force:
        raise ConfigError(f"{paths.dir} already holds {', '.join(existing)}; use --force to replace them")
    paths.dir.mkdir(parents=True, exist_ok=True, mode=0o700)

    now = datetime.datetime.now(datetime.UTC)
    not_before, not_after = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=valid_days)

    def name(cn: str) -> x509.Name:
        return x509.Name(
            [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "handover rig"), x509.NameAttribute(NameOID.COMMON_NAME, cn)]
        )

    def write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
        pem = key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, KEY_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        os.chmod(path, KEY_MODE)  # an existing file keeps its mode on O_CREAT

    def write_cert(path: Path, cert: x509.Certificate) -> None:
        path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        os.chmod(path, CERT_MODE)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(name("handover rig CA"))
        .issuer_name(name("handover rig CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    write_key(paths.ca_key, ca_key)
    write_cert(paths.ca, ca_cert)
    for identity in IDENTITIES:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(name(identity))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH]),
                critical=False,
            )
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        )
        if identity == "router":
            builder = builder.add_extension(x509.SubjectAlternativeName(_san(ROUTER_HOSTS)), critical=False)
        write_key(paths.key(identity), key)
        write_cert(paths.cert(identity), builder.sign(ca_key, hashes.SHA256()))
    return paths


def _san(hosts: tuple[str, ...]) -> list:
    from cryptography import x509

    out: list = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def put_rights(rig: str = keys.DEFAULT_RIG_NAME) -> dict[str, tuple[str, ...]]:
    """Identity -> the key expressions it alone may put on, from the wiring table's publisher column
    (every typed or raw row; ``{arm}`` becomes ``*``; a per-controller row gives each controller its own
    key only, so ``standby`` cannot command as ``controller``). Sorted, without duplicates."""
    rights: dict[str, set[str]] = {}
    for r in keys.WIRING:
        if r.kind not in ("pub", "raw"):
            continue
        for process in r.publishers:
            ctl = process if r.per_controller else None
            ke = keys.key_all_arms(r.name, rig, ctl) if r.per_arm else keys.key(r.name, rig, controller=ctl)
            rights.setdefault(identity_of(process), set()).add(ke)
    return {identity: tuple(sorted(kes)) for identity, kes in sorted(rights.items())}


PRESENCE_KINDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "queryable": ("status", QUERYABLE_MESSAGES),
    "liveliness": ("token", TOKEN_MESSAGES),
}
"""Wiring row kind of a per-service row -> (the right's name in :func:`presence_rights`, its messages)."""


def presence_rights(rig: str = keys.DEFAULT_RIG_NAME) -> dict[str, dict[str, tuple[str, ...]]]:
    """Identity -> ``{"status": keys, "token": keys}``: the concrete key of each per-service row of
    the wiring table (``<process>/status``, ``<process>/alive``) for each process it speaks for (a
    service its own, the ``tool`` identity every tool of :data:`shared.TOOLS`). An identity may
    declare a queryable and reply only on its ``status`` keys, a liveliness token only on its
    ``token`` keys. Sorted, without duplicates."""
    rights: dict[str, dict[str, set[str]]] = {}
    for r in keys.WIRING:
        if not r.per_service:
            continue
        right = PRESENCE_KINDS[r.kind][0]
        for process in (*SERVICES, *TOOLS):
            mine = rights.setdefault(identity_of(process), {}).setdefault(right, set())
            mine.add(keys.key(r.name, rig, service=process))
    return {
        identity: {right: tuple(sorted(kes)) for right, kes in sorted(by.items())}
        for identity, by in sorted(rights.items())
    }


def _rule(rule_id: str, flows: list[str], messages: tuple[str, ...], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": list(messages), "key_exprs": key_exprs}


def acl_json(rig: str = keys.DEFAULT_RIG_NAME) -> dict:
    """The router's ``access_control`` section for ``rig`` (see the module docstring): default deny;
    :data:`EVERYONE_MESSAGES` on the rig's keys for everyone; egress of :data:`DELIVERED_MESSAGES`
    to everyone; ingress of puts on each key only from the identity :func:`put_rights` gives it, of
    status queryables and replies and of liveliness tokens only from the identity
    :func:`presence_rights` gives each key."""
    everything = keys.everything(rig)
    rights, presence = put_rights(rig), presence_rights(rig)
    messages = {right: msgs for right, msgs in PRESENCE_KINDS.values()}
    rules = [
        _rule("everyone", ["ingress", "egress"], EVERYONE_MESSAGES, [everything]),
        _rule("deliver", ["egress"], DELIVERED_MESSAGES, [everything]),
    ]
    rules += [_rule(f"put-{identity}", ["ingress"], PUT_MESSAGES, list(kes)) for identity, kes in rights.items()]
    rules += [
        _rule(f"{right}-{identity}", ["ingress"], messages[right], list(kes))
        for identity, by in presence.items()
        for right, kes in by.items()
    ]
    identities = sorted(set(rights) | set(presence))
    subjects = [{"id": "anyone"}] + [{"id": identity, "cert_common_names": [identity]} for identity in identities]
    policies = [{"rules": ["everyone", "deliver"], "subjects": ["anyone"]}]
    policies += [{"rules": [f"put-{identity}"], "subjects": [identity]} for identity in rights]
    policies += [
        {"rules": [f"{right}-{identity}" for right in by], "subjects": [identity]} for identity, by in presence.items()
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_endpoint(port: int, host: str = ROUTER_HOST) -> str:
    """The router's ``tls/<host>:<port>`` endpoint."""
    if not 1 <= port <= 65535:
        raise ConfigError(f"router port {port} out of range 1..65535")
    return f"tls/{host}:{port}"


def _items(pairs: dict[str, object]) -> list[str]:
    return [f"{k}:{json.dumps(v)}" for k, v in pairs.items()]


def router_cfg_items(certs: CertPaths, rig: str = keys.DEFAULT_RIG_NAME) -> list[str]:
    """``--cfg KEY:JSON`` items of the router: TLS only, mutual TLS with the router's certificate,
    no outgoing connections, the ACL of ``rig``. Use with ``mode="router"`` and the listen endpoint."""
    certs.check()
    return _items(
        {
            "connect/endpoints": [],
            "transport/link/protocols": ["tls"],
            "transport/link/tls/root_ca_certificate": str(certs.ca),
            "transport/link/tls/listen_private_key": str(certs.key("router")),
            "transport/link/tls/listen_certificate": str(certs.cert("router")),
            "transport/link/tls/enable_mtls": True,
            "access_control": acl_json(rig),
        }
    )


CLIENT_CONNECT_TIMEOUT_MS = 10_000
"""How long a client's ``zenoh.open`` keeps trying to reach the router before it raises."""


def client_cfg_items(
    certs: CertPaths | None, identity: str | None, connect_timeout_ms: int = CLIENT_CONNECT_TIMEOUT_MS
) -> list[str]:
    """``--cfg KEY:JSON`` items of a client behind the router: no listener, TLS to the CA,
    ``identity``'s certificate (None: none, so the router refuses it), ``zenoh.open`` waits up to
    ``connect_timeout_ms`` for the router and then raises. Use with ``mode="client"``, low latency
    off (the router's transport is a normal one) and ``connect=[router endpoint]``
    (:func:`client_args`, :func:`client_config`)."""
    items: dict[str, object] = {
        "listen/endpoints": [],
        "connect/timeout_ms": connect_timeout_ms,
        "connect/exit_on_failure": True,
    }
    if certs is not None:
        items["transport/link/tls/root_ca_certificate"] = str(certs.check().ca)
        if identity is not None:
            items["transport/link/tls/connect_private_key"] = str(certs.key(identity))
            items["transport/link/tls/connect_certificate"] = str(certs.cert(identity))
            items["transport/link/tls/enable_mtls"] = True
    return _items(items)


def client_args(certs: CertPaths, identity: str, endpoint: str) -> list[str]:
    """The standard session flags that put a service behind the router as ``identity``."""
    out = ["--mode", "client", "--connect", endpoint, "--no-lowlatency"]
    for item in client_cfg_items(certs, identity):
        out += ["--cfg", item]
    return out


def client_config(
    certs: CertPaths | None, identity: str | None, endpoint: str, connect_timeout_ms: int = CLIENT_CONNECT_TIMEOUT_MS
) -> zenoh.Config:
    """The zenoh.Config of an in-process client (a tool, a test) behind the router as ``identity``."""
    return make_config(
        None,
        mode="client",
        connect=[endpoint],
        lowlatency=False,
        await_peers=False,
        cfg=client_cfg_items(certs, identity, connect_timeout_ms),
    )
