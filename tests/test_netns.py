"""The rig split across hosts: ``handover up --hosts netns`` (:mod:`handover.hosts.netns`) and the link
emulator between them (:mod:`handover.hosts.link`).

The relay tests run anywhere: loopback sockets, no root. Their timing assertions are lower bounds
the relay guarantees (it never writes a chunk before its release time) plus upper bounds loose
enough for a loaded 2-core host. The namespace tests need root and ``ip`` and skip with the reason
elsewhere. The two runs across namespaces assert completion, the paper's 4 N bound, how the run
ends, and that every inter-host byte went through the relays (a 5 ms one-way delay shows as at
least 10 ms on the plant-measured round trip); their timing figures are the README's business.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from builders import INTERNAL_FORCE_BOUND_N, run_up
from helpers_zenoh import free_port_block

from handover.hosts import netns
from handover.hosts.link import LinkSpec, Partition, Relay, RelaySpec

ROOT = Path(__file__).resolve().parents[1]
LOOSE_S = 0.05
"""Slack allowed above a relay's configured delay or hold on this loaded 2-core host (s)."""
NO_NETNS = netns.unavailable_reason()

needs_netns = pytest.mark.skipif(bool(NO_NETNS), reason=f"split rig unavailable: {NO_NETNS}")


# ---- the relay, on loopback (no root) ----


class Echo:
    """A loopback TCP echo server (one connection at a time), stopped by :meth:`close`."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.address = self.server.getsockname()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while True:
            try:
                c, _ = self.server.accept()
            except OSError:
                return
            with c:
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                try:
                    while data := c.recv(65536):
                        c.sendall(data)
                except OSError:
                    pass

    def close(self) -> None:
        self.server.close()


@pytest.fixture
def echo():
    e = Echo()
    yield e
    e.close()


def relay_to(target, link: LinkSpec, partition: Partition | None = None) -> Relay:
    return Relay(RelaySpec("test", ("127.0.0.1", 0), target), link, partition or Partition(link.partition_mode))


def connect_to(address) -> socket.socket:
    c = socket.create_connection(address, timeout=5.0)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return c


def connect(relay: Relay) -> socket.socket:
    return connect_to(relay.address)


def recv_exactly(c: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        data = c.recv(n - len(out))
        if not data:
            raise ConnectionError(f"closed after {len(out)} of {n} bytes")
        out += data
    return out


def round_trips_s(relay: Relay, n: int = 20, size: int = 200) -> np.ndarray:
    out = []
    with connect(relay) as c:
        for i in range(n):
            payload = bytes([i % 256]) * size
            t0 = time.monotonic()
            c.sendall(payload)
            assert recv_exactly(c, size) == payload
            out.append(time.monotonic() - t0)
    return np.array(out)


@pytest.mark.live
def test_a_relay_delays_each_direction_by_its_one_way_delay(echo):
    fast, slow = relay_to(echo.address, LinkSpec()), relay_to(echo.address, LinkSpec(delay_ms=5.0))
    try:
        rtt0, rtt5 = round_trips_s(fast), round_trips_s(slow)
    finally:
        fast.close()
        slow.close()
    assert rtt5.min() >= 2 * 5e-3  # never before its release time, one way each
    assert np.median(rtt5) - np.median(rtt0) == pytest.approx(10e-3, abs=LOOSE_S / 5)
    assert np.median(rtt5) < 10e-3 + LOOSE_S
    st = slow.stats()
    assert st["connections"] == 1 and st["forward"]["chunks"] == st["back"]["chunks"] == 20
    assert st["forward"]["bytes"] == st["back"]["bytes"] == 20 * 200
    assert 5.0 <= st["forward"]["delay_ms"]["p50"] < 5.0 + 1e3 * LOOSE_S


@pytest.mark.live
def test_jitter_varies_the_delay_but_never_reorders_bytes(echo):
    relay = relay_to(echo.address, LinkSpec(delay_ms=4.0, jitter_ms=3.0, seed=1))
    sent = b"".join(i.to_bytes(4, "big") for i in range(2000))
    try:
        with connect(relay) as c:
            got = bytearray()
            for i in range(0, len(sent), 40):  # 200 chunks, 0.5 ms apart: closer than the jitter
                c.sendall(sent[i : i + 40])
                time.sleep(0.0005)
                c.setblocking(False)
                with contextlib.suppress(BlockingIOError):
                    got += c.recv(65536)
                c.setblocking(True)
            while len(got) < len(sent):
                got += c.recv(65536)
    finally:
        relay.close()
    assert bytes(got) == sent
    pipe = next(p for p in relay.pipes if p.name.endswith(">"))
    delays = np.frombuffer(pipe.delays_s, dtype="d")
    assert delays.min() >= (4.0 - 3.0) * 1e-3
    assert delays.max() - delays.min() > 2e-3  # the jitter is there


@pytest.mark.live
def test_a_hold_partition_holds_every_byte_for_its_duration_and_loses_none(echo):
    partition = Partition("hold")
    relay = relay_to(echo.address, LinkSpec(), partition)
    try:
        with connect(relay) as c:
            c.sendall(b"before")
            assert recv_exactly(c, 6) == b"before"
            partition.start(0.2)
            t0 = time.monotonic()
            c.sendall(b"during")
            assert recv_exactly(c, 6) == b"during"
            held = time.monotonic() - t0
            t1 = time.monotonic()
            c.sendall(b"after!")
            assert recv_exactly(c, 6) == b"after!"
            after = time.monotonic() - t1
    finally:
        relay.close()
    assert 0.2 - 0.002 <= held < 0.2 + LOOSE_S
    assert after < LOOSE_S
    assert relay.stats()["connections"] == 1


@pytest.mark.live
def test_a_drop_partition_resets_connections_and_refuses_new_ones_until_its_end(echo):
    partition = Partition("drop")
    relay = relay_to(echo.address, LinkSpec(), partition)
    try:
        c = connect(relay)
        c.sendall(b"x")
        assert recv_exactly(c, 1) == b"x"
        partition.start(0.3)
        with pytest.raises((ConnectionError, OSError)):
            c.settimeout(2.0)
            c.sendall(b"y")
            recv_exactly(c, 1)
        c.close()
        refused = connect(relay)  # accepted by the kernel, closed by the relay at once
        refused.settimeout(2.0)
        assert refused.recv(1) == b""
        refused.close()
        time.sleep(max(0.0, partition.end_s - time.monotonic()))
        assert round_trips_s(relay, n=3).size == 3
    finally:
        relay.close()
    assert relay.stats()["refused"] >= 1
    assert relay.stats()["connections"] == 2


@pytest.mark.live
def test_the_link_process_partitions_on_sigusr1_and_writes_its_figures_on_sigterm(echo, tmp_path):
    port = free_port_block(1)
    stats = tmp_path / "stats.json"
    spec = tmp_path / "spec.json"
    spec.write_text(
        json.dumps(
            {
                "link": {"delay_ms": 1.0, "partition_for_s": 1.0},
                "stats": str(stats),
                "relays": [{"name": "a->b", "listen": ["127.0.0.1", port], "target": list(echo.address)}],
            }
        )
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "handover.cli", "link", "--spec", str(spec)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        while "relays up" not in (line := proc.stdout.readline()):
            assert line, "handover link ended before its relays were up"
        with connect_to(("127.0.0.1", port)) as c:
            c.sendall(b"a")
            assert recv_exactly(c, 1) == b"a"
            t_signal = time.monotonic()
            proc.send_signal(signal.SIGUSR1)
            while "partition (hold) of 1.000 s started" not in (line := proc.stdout.readline()):
                assert line, "handover link ended before the partition"
            c.sendall(b"b")
            assert recv_exactly(c, 1) == b"b"
            assert time.monotonic() - t_signal >= 1.0  # it started after the signal and held the byte
    finally:
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=20)[0]
    assert proc.returncode == 0, out
    figures = json.loads(stats.read_text())
    assert figures["partitions_started"] == 1
    fwd = figures["relays"]["a->b"]["forward"]
    assert fwd["chunks"] == 2 and fwd["delay_ms"]["p50"] >= 1.0
    assert fwd["delay_ms"]["max"] >= 500.0  # "b" waited in the relay, not in the test


@pytest.mark.unit
def test_link_flags_need_hosts_netns_and_valid_values():
    from handover import cli

    assert cli.main(["up", "--link-delay-ms", "5"]) == 2
    assert cli.main(["up", "--partition-at", "8"]) == 2
    assert cli.main(["up", "--hosts", "netns", "--clock-offsets", "0,50"]) == 2
    assert cli.main(["up", "--hosts", "netns", "--link-jitter-ms", "-1"]) == 2
    assert cli.main(["up", "--hosts", "netns", "--secure"]) == 2


@pytest.mark.unit
def test_without_root_the_split_rig_says_what_it_needs(monkeypatch, capsys):
    from handover import cli

    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert "needs root" in netns.unavailable_reason()
    assert cli.main(["up", "--hosts", "netns", "--quiet"]) == 1
    assert "handover up: --hosts netns needs root" in capsys.readouterr().err
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    monkeypatch.setattr(netns.shutil, "which", lambda name: None)
    assert "needs iproute2's 'ip'" in netns.unavailable_reason()


# ---- namespaces (root) ----


def leftovers(topo: netns.Topology) -> list[str]:
    names, links = netns.existing()
    ours = {h.namespace for h in topo.hosts.values()} | {h.veth_root for h in topo.hosts.values()}
    return sorted(ours & (set(names) | set(links)))


@pytest.mark.live
@needs_netns
def test_split_hosts_are_removed_after_an_exception():
    topo = netns.plan(free_port_block(3))
    with pytest.raises(RuntimeError, match="inside"), netns.SplitHosts(topo):
        assert len(leftovers(topo)) == 6
        probe = (
            "import socket, sys\n"
            "try:\n"
            "    socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=2)\n"
            "except OSError as exc:\n"
            "    print(exc.strerror)\n"
        )
        for target in (topo.hosts["controller"].ns_addr, topo.hosts["controller"].root_addr):
            done = subprocess.run(
                ["ip", "netns", "exec", topo.hosts["plant"].namespace, sys.executable, "-c", probe, target, "80"],
                capture_output=True,
                text=True,
                timeout=20,
            )
            # no route between namespaces, whatever address a peer gossips: only through the relays
            assert done.stdout.strip() == "Network is unreachable", (target, done.stdout, done.stderr)
        raise RuntimeError("inside")
    assert leftovers(topo) == []


@pytest.mark.live
@needs_netns
def test_what_a_killed_run_left_behind_is_removed():
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = f"{netns.NAME_PREFIX}{dead.pid}n0-plant"
    veth = f"h{dead.pid}n0v"
    subprocess.run(["ip", "netns", "add", stale], check=True)
    subprocess.run(["ip", "link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", stale], check=True)
    live = netns.plan(free_port_block(3))
    with netns.SplitHosts(live):
        removed = netns.remove_stale()
        assert stale in removed
        assert len(leftovers(live)) == 6  # a live run's are kept
    names, links = netns.existing()
    assert stale not in names and veth not in links


@pytest.mark.live
@needs_netns
def test_ctrl_c_during_start_up_stops_everything_and_removes_the_hosts(tmp_path):
    stop = threading.Event()
    stop.set()  # as the signal handler of `handover up` does on SIGTERM
    before = netns.existing()
    with pytest.raises(KeyboardInterrupt):
        run_up(tmp_path, stop=stop, hosts="netns")
    assert netns.existing() == before
    assert (tmp_path / "plant.log").is_file() and (tmp_path / "links.log").is_file()


def split_run(tmp_path: Path, **kw) -> tuple[dict, str]:
    progress = io.StringIO()
    before = netns.existing()
    shown = (
        "end",
        "completed",
        "max_internal_force_N",
        "safe_state_events",
        "last_fault",
        "deadline_misses",
        "joint_to_torque_rtt_us",
        "plant_watchdog_events",
    )
    got = run_up(tmp_path, progress=progress, shown=shown, hosts="netns", **kw)
    assert netns.existing() == before  # every namespace and veth of the run is gone
    return got, progress.getvalue()


def assert_split_topology(got: dict) -> None:
    hosts = got["hosts"]
    assert hosts["kind"] == "netns" and hosts["shared_memory"] is False
    h = hosts["hosts"]
    assert len({v["namespace"] for v in h.values()}) == len({v["address"] for v in h.values()}) == 3
    relays = hosts["relays"]
    # one dialler per pair: the controller dials the plant and vision, vision the plant
    for pair in ("controller->plant", "controller->vision", "vision->plant"):
        assert relays[pair]["connections"] >= 1, pair
    for pair in ("plant->controller", "vision->controller", "plant->vision"):
        assert relays[pair]["connections"] == 0, pair
    # the control traffic crossed the relay both ways: torques (~2 x 333 Hz), readings (333 Hz)
    assert relays["controller->plant"]["forward"]["bytes"] > 100_000
    assert relays["controller->plant"]["back"]["bytes"] > 100_000


@pytest.mark.live
@needs_netns
def test_the_handover_completes_across_three_namespaces(tmp_path):
    got, progress = split_run(tmp_path)
    assert got["end"] == "done", got
    assert got["completed"] is True
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    assert_split_topology(got)
    offsets = [v["clock_offset_s"] for v in got["hosts"]["hosts"].values()]
    assert len(set(offsets)) == 3  # three hosts, three monotonic clocks
    assert "hosts ho-" in progress


@pytest.mark.live
@needs_netns
def test_five_ms_one_way_and_a_200_ms_partition(tmp_path):
    got, _ = split_run(tmp_path, link=LinkSpec(delay_ms=5.0, partition_for_s=0.2), partition_at_s=8.0)
    assert_split_topology(got)
    assert got["joint_to_torque_rtt_us"]["p50"] >= 2 * 5000.0  # through the relays, both ways
    part = got["hosts"]["link"]["partition"]
    assert part["mode"] == "hold" and part["started_at_sim_s"] == pytest.approx(8.0, abs=0.1)
    held_ms = max(got["hosts"]["relays"]["controller->plant"][d]["delay_ms"]["max"] for d in ("forward", "back"))
    assert held_ms >= 200.0 - 2.0  # the control link was held for the partition
    # measured (README, Across hosts): the joint states stop for 200 ms, the controller goes safe
    # after 50 ms of them (torques stop, the plant's watchdog holds), resumes when they are back,
    # and the hand-over completes
    assert got["safe_state_events"] >= 1 and "joint state stale" in got["last_fault"], got
    assert got["plant_watchdog_events"] >= 1
    assert got["end"] == "done", got
    assert got["completed"] is True
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
