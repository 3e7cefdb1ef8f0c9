"""Access control and encryption: certificates, the ACL derived from the wiring table, and a
secured router (``handover router``) refusing what it must.

The router runs as its own process on a loopback port chosen here; the clients are sessions of
this test process, each a separate Zenoh node that reaches the router only over TLS (client
mode, no listener, multicast scouting off). Waiting is on a first message, never on a sleep:
a session's puts travel in order over its one link, so once a marker put after a forbidden put
has arrived, the forbidden one would have arrived before it. A session's own subscriber hears
its own puts locally (the router never sees that delivery), so the forbidden puts of a session
are checked at the subscriber of another session.
"""

from __future__ import annotations

import io
import json
import stat
import sys
import threading
import time
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest
import zenoh
from builders import INTERNAL_FORCE_BOUND_N
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from helpers_zenoh import ProcessGroup, free_port_block, show_summary, unique_rig

from handover import cli
from handover.hosts.router import refusals_in_log
from services.controller.tips import TipGate
from services.plant.arbiter import Arbiter
from shared import keys, security
from shared.arms import ARMS, Arm
from shared.errors import ConfigError
from shared.messages import GripCommand, TipEstimate
from shared.processes import CONTROLLERS, CORE_SERVICES, OPERATOR, SERVICES, TOOLS
from shared.service_io import AliveWatcher, Presence, query_status

WAIT_S = 10.0
"""Longest wait for a message that must arrive (the router's start-up included)."""
REFUSED_TIMEOUT_MS = 1000
"""How long a client without a certificate tries before its ``zenoh.open`` raises."""


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> security.CertPaths:
    return security.make_certs(tmp_path_factory.mktemp("certs") / "pki")


def _load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


# ------------------------------------------------------------------------------------------------
# certificates


@pytest.mark.unit
def test_every_certificate_chains_to_the_ca_with_its_identity_as_cn(certs):
    ca = _load(certs.ca)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    for identity in security.IDENTITIES:
        cert = _load(certs.cert(identity))
        cert.verify_directly_issued_by(ca)  # raises if the signature or issuer is wrong
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == identity
        assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in eku and ExtendedKeyUsageOID.SERVER_AUTH in eku


@pytest.mark.unit
def test_router_certificate_names_the_hosts_it_listens_on(certs):
    san = _load(certs.cert("router")).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert security.ROUTER_HOST in security.ROUTER_HOSTS
    assert security.router_endpoint(7480) == "tls/localhost:7480"


@pytest.mark.unit
def test_keys_are_private_and_certificates_readable(certs):
    for identity in security.IDENTITIES:
        assert stat.S_IMODE(certs.key(identity).stat().st_mode) == 0o600
        assert stat.S_IMODE(certs.cert(identity).stat().st_mode) == 0o644
    assert stat.S_IMODE(certs.ca_key.stat().st_mode) == 0o600


@pytest.mark.unit
def test_make_certs_refuses_to_overwrite_unless_forced(tmp_path):
    first = security.make_certs(tmp_path / "pki")
    ca_before = first.ca.read_bytes()
    with pytest.raises(ConfigError, match="--force"):
        security.make_certs(tmp_path / "pki")
    assert first.ca.read_bytes() == ca_before
    assert security.make_certs(tmp_path / "pki", force=True).ca.read_bytes() != ca_before
    with pytest.raises(ConfigError, match="handover certs"):
        security.CertPaths(tmp_path / "nothing").check()


@pytest.mark.unit
def test_certs_command_exits_2_on_a_second_run(tmp_path, capsys):
    assert cli.main(["certs", str(tmp_path / "pki")]) == 0
    assert cli.main(["certs", str(tmp_path / "pki")]) == 2
    assert "--force" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# the ACL from the wiring table


@pytest.mark.unit
def test_put_rights_follow_the_wiring_tables_publisher_column():
    rig = "r0"
    rights = security.put_rights(rig)
    assert set(rights) == {"plant", "vision", "controller", "standby", OPERATOR, "tool"}
    p = keys.prefix(rig)
    for controller in CONTROLLERS:  # each controller commands on its own keys only
        assert all(k.startswith(p + controller + "/") for k in rights[controller])
        assert keys.key_all_arms("torque_cmd", rig, controller) in rights[controller]
        assert keys.key_all_arms("grip_cmd", rig, controller) in rights[controller]
    assert all(k.startswith((p + "plant/", p + "eval/")) for k in rights["plant"])
    assert all(k.startswith(p + "vision/") for k in rights["vision"])
    assert keys.key("ground_truth", rig) in rights["plant"]
    assert rights[OPERATOR] == (keys.key("swap_request", rig),)  # the operator asks for swaps, nothing else
    # the tools put only the benchmark's raw keys, never a command
    assert set(rights["tool"]) == {keys.key("bench_ping", rig), keys.key("bench_pong", rig)}
    every_put = {k for kes in rights.values() for k in kes}
    for r in keys.WIRING:
        if r.kind in ("pub", "raw"):
            for process in r.publishers:
                ctl = process if r.per_controller else None
                ke = keys.key_all_arms(r.name, rig, ctl) if r.per_arm else keys.key(r.name, rig, controller=ctl)
                owners = [i for i, kes in rights.items() if ke in kes]
                assert owners == [security.identity_of(process)], (r.name, owners)
    assert len(every_put) == sum(len(r.publishers) for r in keys.WIRING if r.kind in ("pub", "raw"))


@pytest.mark.unit
def test_acl_denies_by_default_and_grants_puts_only_by_certificate():
    acl = security.acl_json("r0")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert "put" not in rules["everyone"]["messages"]
    assert rules["deliver"]["flows"] == ["egress"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert "cert_common_names" not in subjects["anyone"]
    for identity in ("plant", "vision", "controller", "tool"):
        assert subjects[identity]["cert_common_names"] == [identity]
        assert {"rules": [f"put-{identity}"], "subjects": [identity]} in acl["policies"]
        assert rules[f"put-{identity}"]["flows"] == ["ingress"]
    assert {"rules": ["everyone", "deliver"], "subjects": ["anyone"]} in acl["policies"]


def _may_put(acl: dict, identity: str, key_expr: str) -> bool:
    """Whether the router holding ``acl`` takes a put on the concrete key ``key_expr`` from a client
    whose certificate's CN is ``identity`` (:func:`_may`)."""
    return _may(acl, identity, "put", key_expr)


def _may(acl: dict, identity: str, message: str, key_expr: str) -> bool:
    """Whether the router holding ``acl`` lets ``message`` (``put``, ``liveliness_token``, ...) in on
    the concrete key ``key_expr`` from a client whose certificate's CN is ``identity``: some allow
    rule of a policy whose subject is that client (the ``anyone`` subject, no certificate constraint,
    or one naming the CN) lets ``message`` in on a key expression that includes the key; otherwise
    the default."""
    subjects = {s["id"] for s in acl["subjects"] if identity in s.get("cert_common_names", [identity])}
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        if not subjects.intersection(policy["subjects"]):
            continue
        for r in (rules[i] for i in policy["rules"]):
            assert r["permission"] == "allow"  # no deny rule, so the first match decides
            if (
                "ingress" in r["flows"]
                and message in r["messages"]
                and any(zenoh.KeyExpr(ke).includes(zenoh.KeyExpr(key_expr)) for ke in r["key_exprs"])
            ):
                return True
    return acl["default_permission"] == "allow"


def _concrete_keys(rig: str) -> dict[str, str]:
    """Every concrete key of the wiring table for ``rig`` (each arm, each service, each controller) ->
    its row's name."""
    out = {}
    for r in keys.WIRING:
        for arm in ARMS if r.per_arm else (None,):
            for service in SERVICES if r.per_service else (None,):
                for ctl in CONTROLLERS if r.per_controller else (None,):
                    out[keys.key(r.name, rig, arm=arm, service=service, controller=ctl)] = r.name
    return out


@pytest.mark.unit
def test_acl_lets_each_identity_put_exactly_the_keys_the_wiring_table_says_it_publishes():
    """The generated ACL evaluated for every identity on every key of the table (and keys outside
    it), against the table read directly: a put rule wider than its publisher's rows (``handover/<rig>/**``)
    or naming another process's key fails here, with no router."""
    rig = "r0"
    acl = security.acl_json(rig)
    puts = {r.name for r in keys.WIRING if r.kind in ("pub", "raw")}
    assert all(p in (*SERVICES, *TOOLS, OPERATOR) for r in keys.WIRING if r.name in puts for p in r.publishers)
    table = _concrete_keys(rig)
    # who puts on each concrete key: its row's publisher, a per-controller key's own controller; tools share one
    publisher = {
        k: security.identity_of(keys.controller_of(k) if keys.row(name).per_controller else keys.row(name).publisher)
        for k, name in table.items()
        if name in puts
    }
    strangers = [
        "handover/r0/controller/arm1/anything",
        "handover/r0/vision/tip_estimate/x",
        "handover/r0/x",
        keys.key("torque_cmd", "r1", arm=Arm.ARM1),
        keys.key("tip_estimate", "r1"),
    ]
    for identity in ("plant", "vision", "controller", "standby", OPERATOR, "tool", "router", "nobody"):
        got = {k for k in list(table) + strangers if _may_put(acl, identity, k)}
        want = {k for k in table if publisher.get(k) == identity}
        assert got == want, (identity, sorted(got ^ want))
    # the cases the ACL exists for, spelled out
    for arm in ARMS:
        for cmd in ("torque_cmd", "grip_cmd"):
            assert _may_put(acl, "controller", keys.key(cmd, rig, arm=arm))
            assert not any(_may_put(acl, who, keys.key(cmd, rig, arm=arm)) for who in ("vision", "plant", "tool"))
    assert not _may_put(acl, "vision", keys.key("period_state", rig))
    assert not _may_put(acl, "controller", keys.key("tip_estimate", rig))
    assert _may_put(acl, "plant", keys.key("ground_truth", rig))
    assert _may_put(acl, "tool", keys.key("bench_ping", rig))


@pytest.mark.unit
def test_acl_lets_each_identity_declare_only_its_own_token_and_status_queryable():
    """The same evaluation for what a process sends in besides puts: a liveliness token only on its
    own ``<process>/alive``, a queryable and a reply only on its own ``<process>/status`` (the tools'
    under the ``tool`` identity), read from the wiring table's per-service rows; subscribing and
    querying stay open to every identity on every key of the rig."""
    rig = "r0"
    acl = security.acl_json(rig)
    table = _concrete_keys(rig)
    tools = {keys.key(n, rig, service=t) for n in ("alive", "status") for t in TOOLS}
    strangers = ["handover/r0/plant/alive/x", "handover/r0/x/alive", keys.alive_key("plant", "r1")]
    every = sorted(set(table) | tools | set(strangers))
    row_of = {k: keys.row_of(k, rig) for k in every}

    def speaks_for(identity: str, k: str) -> bool:
        process = keys.service_of(k)
        return process in SERVICES + TOOLS and security.identity_of(process) == identity

    def own(identity: str, row_name: str) -> set[str]:
        return {k for k in every if (r := row_of[k]) is not None and r.name == row_name and speaks_for(identity, k)}

    for identity in ("plant", "vision", "controller", "tool", "router", "nobody"):
        for message, row_name in (("liveliness_token", "alive"), ("declare_queryable", "status"), ("reply", "status")):
            got = {k for k in every if _may(acl, identity, message, k)}
            assert got == own(identity, row_name), (identity, message, sorted(got ^ own(identity, row_name)))
        for message in ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"):
            assert all(_may(acl, identity, message, k) for k in table), (identity, message)
    # the cases the rule exists for, spelled out
    for service in SERVICES:
        assert not _may(acl, "tool", "liveliness_token", keys.alive_key(service, rig))
        assert not _may(acl, "tool", "reply", keys.status_key(service, rig))
        others = [i for i in SERVICES if i != service]
        assert not any(_may(acl, i, "declare_queryable", keys.status_key(service, rig)) for i in others)
        assert _may(acl, service, "liveliness_token", keys.alive_key(service, rig))
    assert _may(acl, "tool", "liveliness_token", keys.alive_key("recorder", rig))


@pytest.mark.unit
def test_identity_of_refuses_an_unknown_process():
    assert security.identity_of("recorder") == "tool"
    with pytest.raises(ConfigError, match="neither"):
        security.identity_of("intruder")


@pytest.mark.unit
def test_refusals_are_counted_from_the_routers_log_colours_and_all(tmp_path):
    """Zenoh colours its log fields even into a file; a refusal is the interceptor's drop line."""
    log = tmp_path / "router.log"
    assert refusals_in_log(log) is None  # no log: not measured, not 0
    drop = "\x1b[2mzenoh::net::routing::interceptor\x1b[0m\x1b[2m:\x1b[0m Msg intercepted!"
    log.write_text(
        "2026-12-17 17:12:03,970 INFO handover.router: router of rig r0 listening\n"
        f"\x1b[2m2026-12-17T17:12:05.284785Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-0 ThreadId(09) {drop}\n"
        "2026-12-17T17:12:05.285332Z TRACE rx-0 ThreadId(09) zenoh::net::routing::interceptor: Msg intercepted!\n"
        "2026-12-17T17:12:05.285400Z ERROR zenoh: something else\n"
    )
    assert refusals_in_log(log) == 2


@pytest.mark.unit
def test_router_refuses_a_plain_tcp_listener(capsys, certs):
    assert cli.main(["router", "--certs", str(certs.dir), "--listen", "tcp/127.0.0.1:7999"]) == 2
    assert "tls/" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# a secured router


@pytest.fixture(scope="module")
def router(certs, tmp_path_factory):
    """``handover router`` on a free loopback port for one rig: (endpoint, rig, its log file); stopped
    after the module."""
    port, rig = free_port_block(1), unique_rig("sec")
    log_dir = tmp_path_factory.mktemp("router")
    with ProcessGroup(log_dir) as procs:
        procs.start(
            "router",
            [
                sys.executable,
                "-m",
                "handover.cli",
                "router",
                "--certs",
                str(certs.dir),
                "--port-base",
                str(port),
                "--rig",
                rig,
            ],
        )
        yield security.router_endpoint(port), rig, log_dir / "router.log"


def _open(certs, identity, endpoint) -> zenoh.Session:
    """A client session as ``identity``; retries while the router process starts (up to WAIT_S)."""
    t_end = time.monotonic() + WAIT_S
    while True:
        try:
            return zenoh.open(security.client_config(certs, identity, endpoint, REFUSED_TIMEOUT_MS))
        except zenoh.ZError:
            if time.monotonic() > t_end:
                raise


class Received:
    """Payloads received per key, with a condition to wait on."""

    def __init__(self) -> None:
        self.payloads: dict[str, list[bytes]] = {}
        self._cv = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cv:
            self.payloads.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())
            self._cv.notify_all()

    def wait_for(self, key: str, payload: bytes, timeout_s: float = WAIT_S) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: payload in self.payloads.get(key, []), timeout_s)


@pytest.mark.live
def test_router_reports_mtls_and_acl(router, certs):
    endpoint, rig, _ = router
    with _open(certs, "tool", endpoint) as s:
        t_end = time.monotonic() + WAIT_S
        while True:  # the router declares its status queryable just after it listens
            try:
                status = query_status(s, "router", rig, timeout_s=1.0)
                break
            except Exception:
                if time.monotonic() > t_end:
                    raise
    assert status["mtls"] is True and status["acl"] is True
    assert status["default_permission"] == "deny" and status["router"] == endpoint
    assert status["mode"] == "router"


@pytest.mark.live
def test_client_without_certificate_cannot_open_a_session(router, certs):
    endpoint, _, _ = router
    with _open(certs, "plant", endpoint):  # the router is up and accepts a certified client ...
        pass
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # ... but refuses one without a certificate
        zenoh.open(security.client_config(certs, None, endpoint, REFUSED_TIMEOUT_MS))
    assert time.monotonic() - t0 < 5.0


@pytest.mark.live
def test_tool_subscribes_but_its_command_puts_never_reach_the_plant(router, certs):
    endpoint, rig, _ = router
    torque, grip = keys.key("torque_cmd", rig, arm=Arm.ARM1), keys.key("grip_cmd", rig, arm=Arm.ARM1)
    tool_marker = keys.key("bench_ping", rig)  # a put the tool may make
    plant_marker = keys.key("plant_fault", rig)  # a put the plant may make
    at_plant, at_tool = Received(), Received()
    with (
        _open(certs, "plant", endpoint) as plant,
        _open(certs, "controller", endpoint) as controller,
        _open(certs, "tool", endpoint) as tool,
    ):
        for k in (torque, grip, tool_marker):
            plant.declare_subscriber(k, at_plant)
        for k in (torque, plant_marker):
            tool.declare_subscriber(k, at_tool)
        # the controller's puts arrive (retried until the subscriptions have reached the router)
        t_end = time.monotonic() + WAIT_S
        while not (at_plant.wait_for(torque, b"controller", 0.05) and at_tool.wait_for(torque, b"controller", 0.0)):
            assert time.monotonic() < t_end, at_plant.payloads
            controller.put(torque, b"controller")
        controller.put(grip, b"controller")
        assert at_plant.wait_for(grip, b"controller")
        # forged commands, each followed by a put its sender may make on the same link
        tool.put(torque, b"tool")
        tool.put(grip, b"tool")
        tool.put(tool_marker, b"tool")
        plant.put(torque, b"plant")  # the plant's own subscriber hears it locally; the tool must not
        plant.put(plant_marker, b"plant")
        assert at_plant.wait_for(tool_marker, b"tool"), at_plant.payloads
        assert at_tool.wait_for(plant_marker, b"plant"), at_tool.payloads
        # each session may also hear its own put (local delivery, not through the router): leave it out
        assert set(at_plant.payloads[torque]) - {b"plant"} == {b"controller"}
        assert set(at_plant.payloads[grip]) == {b"controller"}
        assert set(at_tool.payloads[torque]) - {b"tool"} == {b"controller"}


def _refusals(log: Path, at_least: int) -> int:
    """The router's count of refused messages (:func:`handover.hosts.router.refusals_in_log`), once it
    has reached ``at_least`` or after WAIT_S: the log line is written on the router's thread."""
    t_end = time.monotonic() + WAIT_S
    while True:
        n = refusals_in_log(log)
        assert n is not None, f"no router log at {log}"
        if n >= at_least or time.monotonic() > t_end:
            return n
        time.sleep(0.01)


def _replies(session: zenoh.Session, key_expr: str) -> list[str]:
    return [r.result.payload.to_string() for r in session.get(key_expr, timeout=1.0)]


@pytest.mark.live
def test_a_tool_can_neither_fake_a_services_token_nor_answer_its_status(router, certs):
    """A tool certificate declares vision's and the controller's ``alive`` tokens and queryables on
    the plant's and vision's ``status``: the router refuses the four declarations (counted in its log),
    so another client sees neither token and the plant's status has one answer, the plant's own.
    Then the tool declares its own presence (``harness``) on the same link, which gets through: once
    it is seen, the fakes would have been seen before it."""
    endpoint, rig, log = router
    before = refusals_in_log(log) or 0
    fake = json.dumps({"who": "tool"})
    with (
        _open(certs, "plant", endpoint) as plant,
        _open(certs, "controller", endpoint) as controller,
        _open(certs, "tool", endpoint) as tool,
        Presence(plant, "plant", rig, lambda: {"who": "plant"}),
        AliveWatcher(controller, rig) as alive,
    ):
        assert alive.wait_alive({"plant", "router"}, WAIT_S)
        fakes = [tool.liveliness().declare_token(keys.alive_key(s, rig)) for s in ("vision", "controller")]
        for service in ("plant", "vision"):
            status_key = keys.status_key(service, rig)
            fakes.append(tool.declare_queryable(status_key, lambda q, k=status_key: q.reply(k, fake)))
        with Presence(tool, "harness", rig, lambda: {"who": "harness"}):
            assert alive.wait_alive({"harness"}, WAIT_S)
            assert query_status(controller, "harness", rig)["who"] == "harness"
            assert alive.alive() == {"router", "plant", "harness"}
            plant_answers = [json.loads(r)["who"] for r in _replies(controller, keys.status_key("plant", rig))]
            assert plant_answers == ["plant"]
            assert query_status(controller, "plant", rig)["who"] == "plant"
            assert _replies(controller, keys.status_key("vision", rig)) == []
            assert _refusals(log, before + 4) - before == 4, log.read_text()[-2000:]
        for f in fakes:
            f.undeclare()


@pytest.mark.live
def test_the_open_rigs_forgeries_with_a_sniffed_epoch_are_refused_by_the_router(router, certs):
    """The two forgeries the open rig obeys, on the secured one: a tool sniffs the controller's grip
    command and vision's tip estimate, copies their epochs (and the next ``seq``) and puts a grip
    release and a tip estimate of its own. The plant's and the controller's own epoch rules would take
    both (checked here on the forged messages: only the router can stop them); the router refuses both
    puts (the tool's identity publishes neither key), so the plant and the controller receive the
    genuine messages only."""
    endpoint, rig, log = router
    grip_key, tip_key, marker = (
        keys.key("grip_cmd", rig, arm=Arm.ARM1),
        keys.key("tip_estimate", rig),
        keys.key("bench_ping", rig),
    )
    grasp = GripCommand(seq=0, t_sim_s=5.0, arm=Arm.ARM1, close=True, request_id=1).encode()
    seen = TipEstimate(
        seq=0, t_sim_s=5.0, p_W_tip_xy=np.zeros(2), t_capture_s=5.0, pixel=np.zeros(2), found=True, quality=1.0
    ).encode()
    at_plant, at_controller, sniffed = Received(), Received(), Received()
    before = refusals_in_log(log) or 0
    with (
        _open(certs, "plant", endpoint) as plant,
        _open(certs, "controller", endpoint) as controller,
        _open(certs, "vision", endpoint) as vision,
        _open(certs, "tool", endpoint) as tool,
    ):
        for k in (grip_key, marker):
            plant.declare_subscriber(k, at_plant)
        for k in (tip_key, marker):
            controller.declare_subscriber(k, at_controller)
        for k in (grip_key, tip_key):
            tool.declare_subscriber(k, sniffed)
        t_end = time.monotonic() + WAIT_S  # the genuine ones, until every subscription has reached the router
        while not all(
            r.wait_for(k, p, 0.05)
            for r, k, p in [
                (at_plant, grip_key, grasp),
                (at_controller, tip_key, seen),
                (sniffed, grip_key, grasp),
                (sniffed, tip_key, seen),
            ]
        ):
            assert time.monotonic() < t_end, (at_plant.payloads, at_controller.payloads, sniffed.payloads)
            controller.put(grip_key, grasp)
            vision.put(tip_key, seen)
        grip, tip = GripCommand.decode(sniffed.payloads[grip_key][0]), TipEstimate.decode(sniffed.payloads[tip_key][0])
        release = GripCommand(seq=grip.seq + 1, t_sim_s=5.1, arm=Arm.ARM1, close=False, request_id=2, epoch=grip.epoch)
        forged_tip = TipEstimate(
            seq=tip.seq + 1,
            t_sim_s=5.1,
            p_W_tip_xy=np.full(2, 0.3),
            t_capture_s=5.1,
            pixel=np.zeros(2),
            found=True,
            quality=1.0,
            epoch=tip.epoch,
        )
        arbiter = Arbiter(0.003, 100_000_000, 34, lambda a, b: "")
        arbiter.start(grip.epoch, 0, 0.0)
        assert arbiter.grip_verdict("controller", release) == ""  # the plant's epoch rule would obey it
        tips = TipGate(restart_silence_s=1.0)
        tips.check(tip, time.monotonic_ns(), 5.0)
        tips.check(forged_tip, time.monotonic_ns(), 5.1)  # and the controller's would take it (no raise)
        tool.put(grip_key, release.encode())
        tool.put(tip_key, forged_tip.encode())
        tool.put(marker, b"tool")  # a put the tool may make, after the forgeries on the same link
        assert at_plant.wait_for(marker, b"tool") and at_controller.wait_for(marker, b"tool")
        assert {GripCommand.decode(p).close for p in at_plant.payloads[grip_key]} == {True}
        assert {TipEstimate.decode(p).seq for p in at_controller.payloads[tip_key]} == {0}
        assert _refusals(log, before + 2) - before == 2


# ------------------------------------------------------------------------------------------------
# the whole rig behind the router


@pytest.mark.live
def test_up_secure_completes_the_handover_with_acl_and_mtls(tmp_path):
    out = io.StringIO()
    with redirect_stdout(out):
        code = cli.main(["up", "--secure", "--json", "--quiet", "--out", str(tmp_path / "run")])
    got = json.loads(out.getvalue())
    show_summary(
        got,
        "end",
        "completed",
        "max_internal_force_N",
        "deadline_misses",
        "joint_to_torque_rtt_us",
        "cpu_cores",
        "security",
    )
    assert code == 0 and got["completed"] is True, got
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    for field in (
        "end",
        "rejected",
        "deadline_misses",
        "joint_to_torque_rtt_us",
        "lateness_us",
        "camera_fps",
        "cpu_cores",
        "handover_wall_s",
        "phase_times",
        "max_abs_theta_rad",
    ):
        assert field in got, field
    assert got["rejected"] == {"plant": 0, "vision": 0, "controller": 0}
    assert set(got["cpu_cores"]) == {*CORE_SERVICES, "router", "harness", "total"}
    sec = got["security"]
    assert sec["mtls"] is True and sec["acl"] is True and sec["default_permission"] == "deny"
    assert sec["router"].startswith("tls/localhost:")
    assert sec["refused"] == 0  # measured in the router's log: the ACL let the whole run through
    assert (tmp_path / "run" / "router.log").is_file()
    assert (tmp_path / "run" / "certs" / "tool.pem").is_file()


@pytest.mark.unit
def test_up_certs_needs_secure(capsys, tmp_path):
    assert cli.main(["up", "--certs", str(tmp_path)]) == 2
    assert "--secure" in capsys.readouterr().err


@pytest.mark.live
def test_a_forged_takeover_is_refused_by_the_router(router, certs):
    """Issue 20 on the secured rig: a third process announcing itself as a controller cannot command.
    A tool's certificate puts share-1 torque commands on the standby's and the controller's keys, a
    forged Authority naming the standby the leader, and a swap request; the standby's certificate puts
    on the controller's keys (each controller may command only as what it is). The router refuses all
    five puts and counts them; the plant's session receives only the genuine ones (and the operator's
    swap request), each identity's own puts on the same links arriving after the forged ones."""
    endpoint, rig, log = router
    forged = {
        "standby_torque": keys.key("torque_cmd", rig, arm=Arm.ARM1, controller="standby"),
        "controller_torque": keys.key("torque_cmd", rig, arm=Arm.ARM1, controller="controller"),
        "authority": keys.key("authority", rig),
        "swap": keys.key("swap_request", rig),
    }
    at_plant, at_controller = Received(), Received()
    before = refusals_in_log(log) or 0
    with (
        _open(certs, "plant", endpoint) as plant,
        _open(certs, "controller", endpoint) as controller,
        _open(certs, "standby", endpoint) as standby,
        _open(certs, "tool", endpoint) as tool,
        _open(certs, OPERATOR, endpoint) as operator,
    ):
        for k in (forged["standby_torque"], forged["controller_torque"], forged["swap"]):
            plant.declare_subscriber(k, at_plant)
        controller.declare_subscriber(forged["authority"], at_controller)
        t_end = time.monotonic() + WAIT_S  # the genuine ones, until every subscription has reached the router
        while not all(
            r.wait_for(k, p, 0.05)
            for r, k, p in [
                (at_plant, forged["standby_torque"], b"standby"),
                (at_plant, forged["controller_torque"], b"controller"),
                (at_plant, forged["swap"], b"operator"),
                (at_controller, forged["authority"], b"plant"),
            ]
        ):
            assert time.monotonic() < t_end, (at_plant.payloads, at_controller.payloads)
            standby.put(forged["standby_torque"], b"standby")
            controller.put(forged["controller_torque"], b"controller")
            operator.put(forged["swap"], b"operator")
            plant.put(forged["authority"], b"plant")
        for k in forged.values():
            tool.put(k, b"tool")
        standby.put(forged["controller_torque"], b"standby as controller")
        tool.put(keys.key("bench_ping", rig), b"marker")  # a put the tool may make, after its forgeries
        standby.put(forged["standby_torque"], b"standby marker")
        assert at_plant.wait_for(forged["standby_torque"], b"standby marker")
        assert _refusals(log, before + 5) - before == 5, log.read_text()[-2000:]
        seen = {p for r in (at_plant, at_controller) for ps in r.payloads.values() for p in ps}
        assert not seen & {b"tool", b"standby as controller"}, seen
