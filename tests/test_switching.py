"""Switching controllers live (issue 20): a planned swap by Double Bracket Flow between two controller
processes, a failover when the leader dies or stalls, a swap the certificate refuses, and a forged
takeover on the open rig.

Each scenario is one real-time ``handover up --standby`` run (four processes on loopback Zenoh, its
own ports, multicast scouting off), cut short where the behaviour is shown before the hand-over ends.
The fault or the swap lands at sim time 6 s, in the two-hand phase (both hands hold from 4.2 s, the
arm-to-arm flow runs to 10.7 s), during the arm-to-arm flow, where a change of controller costs most.
What each asserts is the README's "Faults and security" table, rows "Switching controllers".
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from builders import INTERNAL_FORCE_BOUND_N, run_up
from helpers_zenoh import free_port_block, unique_rig

from shared import keys
from shared.arms import ARMS
from shared.config import RunConfig
from shared.messages import TorqueCommand
from shared.session import make_config

pytestmark = pytest.mark.live

TILT_BOUND_RAD = 0.05
T_EVENT_S = 6.0
CRASH_APPLIED_PERIODS_MAX = 1
"""Once the plant has heard that a leader's process is gone it fails it over at that end of period, and the
new leader's command is applied from the new authority's first period, or the next (when the Authority
reached it after it had computed that period, it sends that period again at share 1)."""
WATCHDOG_PERIODS = 33
"""The plant's torque watchdog holds the arms after 100 ms (33 periods) without a command: a takeover
must land before it. How long a process's death takes to reach the plant (its liveliness token's DELETE)
is the host's: 2.4 ms median on an idle 2-core host, 18 ms median and 36 ms max beside two busy loops
(bench/bench_kill_latency.py, 10 kill -9s each; docs/faults.md); the rule cannot fail a process over before it knows."""
STALL_TAKEOVER_PERIODS = (10, 13)
"""A stalled (SIGSTOPped) leader is ridden through 10 periods (30 ms) and then failed over: its standby's
first command is applied 10 periods after the first missing one, up to 3 more when it came late."""

SHOWN = (
    "end",
    "completed",
    "fallen",
    "max_internal_force_N",
    "max_abs_theta_rad",
    "max_torque_jump_Nm",
    "max_applied_torque_jump_Nm",
    "max_applied_torque_jump_outside_swaps_Nm",
    "authority",
    "swaps",
    "swaps_refused",
    "failovers",
    "authority_changes",
    "failovers_by_kind",
    "authority_events",
    "plant_watchdog_events",
    "plant_refusals",
    "faults",
)


def _up(tmp_path: Path, run: RunConfig, faults: tuple[str, ...] = (), during=None) -> dict:
    """One ``handover up`` run of ``run`` with ``faults``; ``during(rig, port_base)`` runs on a thread
    beside it (a forger), joined before the summary is returned."""
    port_base, rig = free_port_block(4), unique_rig("sw")
    tmp_path.mkdir(parents=True, exist_ok=True)
    worker = None
    if during is not None:
        worker = threading.Thread(target=during, args=(rig, port_base), daemon=True)
        worker.start()
    try:
        return run_up(tmp_path, run, faults, shown=SHOWN, port_base=port_base, rig=rig)
    finally:
        if worker is not None:
            worker.join(timeout=30.0)


def _standby(**kw) -> RunConfig:
    return RunConfig(standby=True, **kw)


def _sigma(tmp_path: Path) -> np.ndarray:
    """The plant's applied shares per period (n, 2: controller, standby), NaN where no pair was applied."""
    from shared.records import PlantEvalRecord

    return PlantEvalRecord.load(next(tmp_path.rglob("plant_eval.npz"))).shares


JUMP_NOISE = 1.25
"""The applied torque's largest step differs from run to run by the encoders' noise through the
feedback and the real-time jitter (the same seed, another schedule): over the swap's periods a swap run
may step up to this factor above the same periods of the run without the swap (in-process,
deterministic: 13.44 against 12.50 N m, 1.075x; live beside two busy loops 14.24 against 13.10 N m)."""


def _largest_jump_Nm(run_dir: Path, t0_s: float, t1_s: float) -> float:
    """The largest step of the plant's applied torque (N m) from ``t0_s`` to ``t1_s`` of a run's record,
    windowed as the summary windows a swap's own figure (:func:`handover.summary.with_torque_jumps`)."""
    from handover.summary import with_torque_jumps
    from shared.records import PlantEvalRecord

    tau = PlantEvalRecord.load(next(run_dir.rglob("plant_eval.npz"))).tau_applied
    facts = with_torque_jumps({"swaps": [{"t_start": t0_s, "t_done": t1_s}], "failovers": []}, tau, _standby().period_s)
    return facts["swaps"][0]["max_applied_torque_jump_Nm"]


def test_planned_swap_paper_to_redesign_in_the_two_hand_phase(tmp_path):
    """``--standby --standby-design redesign --swap-at-s 6``: authority moves by the DBF from the paper's K
    to the re-designed K while both hands hold, to its end: exactly one change of who commands (the swap)
    and no failover (a stall of either on a loaded host is ridden through, not failed over); the
    hand-over completes, the internal force stays below 4 N, and over the swap's periods the plant's
    applied torque steps no more than over the same periods of the run without the swap (within
    :data:`JUMP_NOISE`; the largest step of a whole run is its first period's, 25-33 N m beside two busy
    loops, which says nothing of the swap)."""
    base = _up(tmp_path / "no_swap", _standby(standby_design="redesign"))
    assert base["completed"] is True and base["swaps"] == [], base["end"]
    assert base["failovers"] == [], base["failovers"]
    got = _up(tmp_path / "swap", _standby(standby_design="redesign", swap_at_s=T_EVENT_S))
    assert got["completed"] is True, got["end"]
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    (swap,) = got["swaps"]
    assert (swap["from"], swap["to"]) == ("controller", "standby") and abs(swap["t_start"] - T_EVENT_S) < 0.05, swap
    assert swap["completed"] is True, swap
    assert got["failovers"] == [] and got["authority_changes"] == {"crash": 0, "stall": 0, "swap": 1}, got["failovers"]
    events = [(a["event"], a["controller"]) for a in got["authority"]]
    assert events[:3] == [("start", "controller"), ("swap", "standby"), ("swap_done", "standby")], events
    sigma = _sigma(tmp_path / "swap")
    applied = ~np.isnan(sigma).any(axis=1)
    np.testing.assert_allclose(sigma[applied].sum(axis=1), 1.0, atol=1e-9)
    blended = applied & (sigma[:, 0] > 0.0) & (sigma[:, 1] > 0.0)
    assert blended.sum() > 300, "the flow moved authority over more than a second of periods"
    k_end = round(got["authority"][2]["t"] / _standby().period_s)
    assert sigma[k_end:][applied[k_end:]][0].tolist() == [0.0, 1.0]  # then the standby holds all, never a split
    without = _largest_jump_Nm(tmp_path / "no_swap", swap["t_start"], swap["t_done"])
    assert swap["max_applied_torque_jump_Nm"] <= JUMP_NOISE * without, (swap["max_applied_torque_jump_Nm"], without)


def test_the_leader_killed_fails_over_once_as_a_crash_when_the_plant_hears_it_and_the_handover_completes(tmp_path):
    """``--standby --fault kill:leader@6`` (the controller that leads at 6 s: ``controller``, since no stall
    fails a leader over before): exactly one failover, a crash (the killed process's liveliness token is
    gone), decided as soon as the plant hears it, the other's warm estimator and sequence applied within
    :data:`CRASH_APPLIED_PERIODS_MAX` period of the new authority, before the watchdog's 100 ms; the
    hand-over completes inside the paper's bounds."""
    got = _up(tmp_path, _standby(), (f"kill:leader@{T_EVENT_S:g}",))
    assert got["completed"] is True, got["end"]
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    assert got["max_abs_theta_rad"] < TILT_BOUND_RAD
    killed = got["faults"][0]["service"]
    (fo,) = got["failovers"]
    assert killed == "controller" and fo["kind"] == "crash" and got["failovers_by_kind"] == {"crash": 1, "stall": 0}
    assert fo["from"] == killed and fo["to"] != killed and got["authority"][-1]["controller"] != killed, fo
    assert 0 <= fo["applied_periods"] <= CRASH_APPLIED_PERIODS_MAX, fo
    assert fo["decided_periods"] >= 1 and fo["takeover_periods"] < WATCHDOG_PERIODS, fo
    assert got["plant_watchdog_events"] == 0


def test_the_leader_paused_fails_over_and_when_continued_never_commands_again(tmp_path):
    """``pause:leader@6+1.5`` (SIGSTOP, SIGCONT 1.5 s later): a stall, not a crash (its process keeps its
    liveliness token): ridden through 30 ms, then exactly one failover (:data:`STALL_TAKEOVER_PERIODS`);
    the continued controller learns from the plant's Authority that it no longer leads, and no share of
    it is applied again (what it sent before it learnt is refused and counted)."""
    got = _up(tmp_path, _standby(), (f"pause:leader@{T_EVENT_S:g}+1.5",))
    assert got["completed"] is True, got["end"]
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    assert got["max_abs_theta_rad"] < TILT_BOUND_RAD
    paused = got["faults"][0]["service"]
    (fo,) = got["failovers"]
    low, high = STALL_TAKEOVER_PERIODS
    assert fo["from"] == paused and fo["kind"] == "stall" and low <= fo["takeover_periods"] <= high, fo
    sigma = _sigma(tmp_path)
    col = 0 if paused == "controller" else 1
    after = sigma[fo["k_missing"] + 1 :]
    after = after[~np.isnan(after).any(axis=1)]
    assert after.size and np.all(after[:, col] == 0.0) and np.all(after[:, 1 - col] == 1.0)
    assert got["plant_watchdog_events"] == 0


def test_a_swap_whose_blend_is_not_certified_is_refused_and_the_run_goes_on(tmp_path):
    """``--standby-design slow --swap-at-s 6``: the paper's K and the slow K are each stable alone but a
    91 % slow blend is not (spectral radius 1.0002): the plant refuses the swap with the certificate's
    reason and the paper's K keeps all authority. Cut short at 7 s."""
    got = _up(tmp_path, _standby(standby_design="slow", swap_at_s=T_EVENT_S, max_duration_s=7.0))
    assert got["end"] == "scenario time budget exceeded", got["end"]
    (refused,) = got["swaps_refused"]
    assert "not certified" in refused["reason"] and "blend is unstable" in refused["reason"], refused
    assert got["swaps"] == [] and "swap" not in got["authority_events"]
    sigma = _sigma(tmp_path)
    applied = sigma[~np.isnan(sigma).any(axis=1)]
    assert np.all((applied == [1.0, 0.0]).all(axis=1) | (applied == [0.0, 1.0]).all(axis=1)), "never a blend"
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N


def _forger(rig: str, port_base: int, out: dict) -> None:
    """A third process on the open rig announcing itself as a controller: it sniffs the standby's
    heartbeat and sends, on the standby's keys, share-1 commands with the sniffed epoch and with an
    epoch of its own, and on the controller's keys commands of its own epoch, each of the newest
    sniffed period (inside the plant's command window), once a second of the plant's physics has run."""
    conf = make_config(None, port_base=port_base)  # a tool's loopback session (connects with retry)
    with zenoh.open(conf) as s:
        newest: list[TorqueCommand] = []
        ready = threading.Event()

        def on_cmd(sample: zenoh.Sample) -> None:
            cmd = TorqueCommand.decode(sample.payload.to_bytes())
            newest[:] = [cmd]
            if cmd.t_sim_s > 1.0:
                ready.set()

        s.declare_subscriber(keys.key("torque_cmd", rig, arm=ARMS[0], controller="standby"), on_cmd)
        if not ready.wait(60.0):
            out["error"] = "no standby heartbeat sniffed"
            return
        sent = 0
        for epoch, controller in (("sniffed", "standby"), (12345, "standby"), (12345, "controller")):
            real = newest[0]
            for arm in ARMS:
                forged = TorqueCommand(
                    seq=real.seq + 1,
                    t_sim_s=real.t_sim_s,
                    arm=arm,
                    k=real.k,  # the newest period: inside the plant's window, judged by the arbiter
                    tau=np.full(6, 5.0),
                    share=1.0,
                    epoch=real.epoch if epoch == "sniffed" else int(epoch),
                )
                s.put(keys.key("torque_cmd", rig, arm=arm, controller=controller), forged.encode())
                sent += 1
        out["sent"] = sent


def test_a_forged_takeover_on_the_open_rig_is_refused_and_counted(tmp_path):
    """A forger claiming authority as ``standby`` (its sniffed epoch, share 1; then an epoch of its own)
    and as ``controller`` (its own epoch): the plant refuses each command (the arbiter: a share the
    schedule does not give the standby, an epoch not bound to the slot; the window, for a period the
    forger sniffed too late) and counts it; no forged command is applied and the genuine controller
    keeps authority. Cut short at 4 s."""
    out: dict = {}
    got = _up(tmp_path, _standby(max_duration_s=4.0), during=lambda rig, port: _forger(rig, port, out))
    assert out.get("sent") == 6, out
    refusals = got["plant_refusals"]
    # each refused and counted: by the arbiter (a share the standby does not hold, an epoch not bound to the
    # slot) or, when the forger's sniffed period was already older than the plant's window, by the window
    assert refusals["share"] + refusals["epoch"] + refusals["window"] >= 6, refusals
    assert got["authority"][0]["controller"] == "controller" and got["plant_watchdog_events"] == 0
    assert all(f["to"] != "controller" or f["from"] == "standby" for f in got["failovers"])
