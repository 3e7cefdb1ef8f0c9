"""The relay along n arms (the paper's future work, §5; services/controller/relay.py, handover/relay.py):
the stations, the scenario, the gated n x n flow, the certificate, the n-arm plant, and the in-process
relays along three and four arms with the issue's targets."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from builders import INTERNAL_FORCE_BOUND_N, decode_with_file_schema

from shared import rig
from shared.arms import Arm
from shared.config import RunConfig
from shared.dbf import DoubleBracketFlow
from shared.errors import ConfigError
from shared.scenario import relay_scenario

RELEASE_RHO = 0.01  # ControllerConfig.release_rho's default


@pytest.mark.unit
def test_relay_stations_stand_along_the_path_on_alternating_sides():
    """Four arms: mounts 0.32 m apart along y, centred under the camera, odd arms at x = -d and even at
    +d, each facing the base; arm 3 holds the handle arm 1 holds (the same grasp point and frame)."""
    p = rig.RigParams(n_arms=4, layout="relay")
    mounts = [rig.mount_pose(arm, p)[0] for arm in p.arms]
    np.testing.assert_allclose([m[1] for m in mounts], [-0.48, -0.16, 0.16, 0.48], atol=1e-12)
    np.testing.assert_allclose([m[0] for m in mounts], [-0.8, 0.8, -0.8, 0.8], atol=1e-12)
    for a, b in ((Arm.ARM1, Arm.ARM3), (Arm.ARM2, Arm.ARM4)):
        for x, y in zip(rig.handle_pose_B(a, p), rig.handle_pose_B(b, p)):
            np.testing.assert_allclose(x, y, atol=1e-12)
    _, model = rig.build_rig(p)
    assert model.nu == 24 and model.neq == 4
    with pytest.raises(ConfigError, match="facing layout has 2 arms"):
        rig.RigParams(n_arms=3)
    with pytest.raises(ConfigError, match="2 to 4 arms"):
        rig.RigParams(n_arms=5, layout="relay")


@pytest.mark.unit
def test_the_relay_reference_runs_from_the_first_station_to_the_last_and_stops():
    """3 arms: from y = -0.30 m at the paper's 3 cm/s; at 20 s it is at +0.30 m and stays there at rest."""
    sc = relay_scenario(3, 0.30)
    p_nom = np.zeros(3)
    assert sc.travel_s == pytest.approx(20.0)
    np.testing.assert_allclose(sc.reference(0.0, p_nom)[0], [0.0, -0.3, 0.0])
    np.testing.assert_allclose(sc.reference(10.0, p_nom)[1], [0.0, 0.03, 0.0])
    for t in (20.0, 25.0):
        p, v = sc.reference(t, p_nom)
        np.testing.assert_allclose(p, [0.0, 0.3, 0.0], atol=1e-12)
        np.testing.assert_array_equal(v, np.zeros(3))


@pytest.mark.unit
@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"arms": 3}, "need --scenario relay"),
        ({"arms": 5, "scenario": "relay"}, "arms must be 2 to 4"),
        ({"arms": 3, "scenario": "relay", "switching": "hard"}, "switching dbf"),
    ],
)
def test_a_relay_the_rig_cannot_run_is_refused_with_the_reason(settings, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig(**settings)


@pytest.mark.unit
def test_the_in_process_relay_refuses_a_standby_and_names_the_live_rig():
    """The standby's relay runs live (two controller processes); in one process it is refused, before the
    run, with where it runs."""
    from handover.relay import run_relay
    from handover.sim import SimConfig

    with pytest.raises(ConfigError, match="runs on the live rig"):
        run_relay(SimConfig(RunConfig(arms=3, scenario="relay", standby=True)))


@pytest.mark.unit
def test_a_share_that_omega_does_not_reach_stays_exactly_zero_under_any_n():
    """The gate that makes an arm grip before its share rises: with Omega coupling arms 1 and 2 only,
    arm 3's share stays exactly 0 for 30 s of flow whatever N says (its N entry the largest); coupled
    to arm 2, it rises."""
    N = np.diag([0.0, 1.0, 3.0])
    Om = np.zeros((3, 3))
    Om[0, 1], Om[1, 0] = 0.02, -0.02
    flow = DoubleBracketFlow(np.diag([1.0, 0.0, 0.0]), N, Om)
    for _ in range(10_000):
        rho = flow.step(0.003)
    assert rho[2] == 0.0
    assert rho[1] > 0.9  # authority went to arm 2, the best-placed arm it could reach
    Om[1, 2], Om[2, 1] = 0.02, -0.02
    flow.set_terms(N, Om)
    for _ in range(3000):
        rho = flow.step(0.003)
    assert rho[2] > 0.5
    assert rho.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.unit
def test_n_decides_where_authority_goes():
    """The environment's N sets the direction: N = diag(1, 0) (arm 1 better placed) keeps arm 1's share
    above 0.95 for 30 s of the paper's Omega; N = diag(0, 1) hands it to arm 2 (the paper's)."""
    Om = np.array([[0.0, 0.02], [-0.02, 0.0]])
    for N, keeps in ((np.diag([1.0, 0.0]), True), (np.diag([0.0, 1.0]), False)):
        flow = DoubleBracketFlow(np.diag([1.0, 0.0]), N, Om)
        for _ in range(10_000):
            rho = flow.step(0.003)
        assert bool(rho[0] > 0.95) == keeps


@pytest.mark.unit
def test_dropping_an_arm_from_the_flow_zeroes_its_share_and_keeps_a_projector():
    rng = np.random.default_rng(3)
    v = rng.normal(size=4)
    v /= np.linalg.norm(v)
    flow = DoubleBracketFlow(np.outer(v, v), np.zeros((4, 4)), np.zeros((4, 4)))
    rho = flow.drop(1).copy()
    H = flow.H
    assert rho[1] == 0.0
    assert rho.sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(H @ H, H, atol=1e-12)
    w = np.delete(v, 1)
    np.testing.assert_allclose(np.delete(rho, 1), w**2 / (w @ w), atol=1e-12)


@pytest.mark.unit
def test_the_relay_blends_are_certified_and_an_unstabilising_k_is_refused(monkeypatch):
    """The vertex LMI over n copies of the printed K holds for 3 and 4 arms; a K that does not stabilise
    Sigma (its gains zeroed) is refused with the reason."""
    from services.controller import relay
    from shared import design

    assert relay.relay_certificate("paper", 0.003, 3) == ""
    assert relay.relay_certificate("paper", 0.003, 4) == ""
    real = design.linear_controller

    def zero_gain(name: str, period_s: float) -> design.LinearController:
        K = real(name, period_s)
        return replace(K, CK=0.0 * K.CK, DK=0.0 * K.DK)

    monkeypatch.setattr(design, "linear_controller", zero_gain)
    relay.relay_certificate.cache_clear()
    try:
        assert "does not stabilise" in relay.relay_certificate("paper", 0.003, 3)
    finally:
        relay.relay_certificate.cache_clear()


@pytest.mark.unit
def test_the_plant_of_a_four_arm_relay_has_a_row_per_arm():
    from services.plant.plant import Plant, PlantConfig

    plant = Plant(PlantConfig(rig_params=rig.RigParams(n_arms=4, layout="relay"), p_W_base_offset_m=(0, -0.48, 0)))
    assert plant.grip_status() == (True, False, False, False)
    assert plant.ground_truth().f_W_hand_on_base_N.shape == (4, 3)
    readings = plant.step_arms(np.zeros((4, 6)), 0.003)
    assert len(readings) == 4 and plant.last_q.shape == (4, 6)
    with pytest.raises(ConfigError, match="has 4 arms"):
        plant.step(np.zeros(6), np.zeros(6), 0.003)


@pytest.fixture(scope="module")
def relay3():
    from handover.relay import run_relay
    from handover.sim import SimConfig

    return run_relay(SimConfig(RunConfig(arms=3, scenario="relay")))


@pytest.mark.inprocess
def test_a_relay_along_three_arms_hands_over_twice_and_arm_3_holds_at_the_end(relay3):
    """The issue's target: completed, 2 completed hand-overs (1 -> 2, 2 -> 3), each two-hand phase below
    4 N, arm 3 alone at the end, the base carried at least 0.6 m."""
    s = relay3.summary
    assert s["completed"] is True, s["last_phase"]
    assert [(h["from"], h["to"], h["completed"]) for h in s["relay"]] == [(1, 2, True), (2, 3, True)]
    assert all(h["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N for h in s["relay"])
    assert s["holder"] == 3
    assert s["base_travel_m"] >= 0.6
    assert s["safe_state_events"] == 0
    # the base came to rest at arm 3's station, where the reference stops (+0.32 m; 0.322 m measured)
    y_end = relay3.arrays["p_base_m"][-1, 1]
    assert abs(y_end - rig.RigParams(n_arms=3, layout="relay").station_y_m(Arm.ARM3)) < 0.02, y_end
    # the one overhead camera sees the tip along the whole path (0.61 / 1.33 / 2.06 mm measured)
    tips = s["tip_tracking"]
    assert tips["found_rate"] >= 0.99 and tips["error_p95_mm"] < 5.0, tips


@pytest.mark.inprocess
def test_in_the_relay_an_arm_grips_before_its_share_rises_and_lets_go_below_the_threshold(relay3):
    """Each new holder's share is exactly 0 at every tick before its grip closed; no arm has a share above
    release_rho without its grip closed; each hand-over's old holder had a share below release_rho at
    the last tick it held (its grip opens on the tick the share fell below it, recorded before the
    controller saw the grip open)."""
    a = relay3.arrays
    rho, held, t = a["rho"], a["holding"], a["t_s"]
    for j in (1, 2):
        first_held = np.nonzero(held[:, j])[0][0]
        assert first_held > 0 and np.all(rho[:first_held, j] == 0.0)
    assert not np.any((rho > RELEASE_RHO) & ~held)
    for h in relay3.summary["relay"]:
        i = h["from"] - 1
        last_held = np.nonzero(held[:, i] & (t < h["t_done"]))[0][-1]
        assert rho[last_held, i] < RELEASE_RHO


@pytest.mark.inprocess
def test_a_relay_writes_its_record_and_figure(relay3, tmp_path):
    import json

    from handover.relay import write_relay

    write_relay(tmp_path, relay3.arrays, relay3.summary, RunConfig(arms=3, scenario="relay"))
    assert json.loads((tmp_path / "summary.json").read_text())["holder"] == 3
    assert np.load(tmp_path / "run.npz")["rho"].shape[1] == 3
    assert (tmp_path / "relay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.inprocess
def test_a_relay_along_four_arms_hands_over_three_times():
    from handover.relay import run_relay
    from handover.sim import SimConfig

    s = run_relay(SimConfig(RunConfig(arms=4, scenario="relay"))).summary
    assert s["completed"] is True, s["last_phase"]
    assert [(h["from"], h["to"]) for h in s["relay"]] == [(1, 2), (2, 3), (3, 4)]
    assert all(h["completed"] and h["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N for h in s["relay"])
    assert s["holder"] == 4
    assert s["base_travel_m"] >= 0.9


@pytest.mark.inprocess
def test_a_relay_that_fails_its_certificate_is_refused_before_the_run(monkeypatch):
    """The controller's builder refuses it, so the in-process relay and the live controller service (which
    both build through it) never run an uncertified blend."""
    import services.controller.build as build
    from handover.relay import run_relay
    from handover.sim import SimConfig

    monkeypatch.setattr(build, "relay_certificate", lambda *a: "not certified: test")
    with pytest.raises(ConfigError, match="refused before the run: not certified"):
        run_relay(SimConfig(RunConfig(arms=3, scenario="relay")))


@pytest.mark.unit
def test_the_relays_extra_arms_draw_their_own_model_error_and_leave_the_two_arms_draws_alone():
    """Arms 3 and 4 get rows of their own (links, encoders), drawn after every two-arm draw, so arms 1
    and 2 keep theirs; arm 3 holds handle 1, so its grasp error is handle 1's."""
    from shared import model_error

    spread = model_error.PRESETS["calibrated"]
    two, four = model_error.draw(spread, 5), model_error.draw(spread, 5, n_arms=4)
    for name in ("link_mass_rel", "link_length_m", "encoder_offset_rad"):
        np.testing.assert_array_equal(getattr(four, name)[:2], getattr(two, name))
        assert getattr(four, name).shape[0] == 4 and not np.array_equal(getattr(four, name)[2], getattr(four, name)[0])
    for name in ("pendulum_rel", "camera_pos_m", "grasp_offset_m"):
        np.testing.assert_array_equal(getattr(four, name), getattr(two, name))
    run = RunConfig(arms=4, scenario="relay", model_error="calibrated", seed=5)
    true = model_error.true_rig_params(run)
    assert len(true.puma_by_arm) == 4 and len(true.handle_offsets_m) == 4
    assert true.handle_offsets_m[2] == true.handle_offsets_m[0]
    assert model_error.encoder_offsets(run) is not None and len(model_error.encoder_offsets(run)) == 4


@pytest.mark.inprocess
def test_a_relay_along_three_arms_with_calibrated_model_error_completes_below_4_n():
    """Seed 0 of the 8 measured in docs/switching.md: the controller's nominal arms, the plant's drawn ones."""
    from handover.relay import run_relay
    from handover.sim import SimConfig

    s = run_relay(SimConfig(RunConfig(arms=3, scenario="relay", model_error="calibrated"))).summary
    assert s["completed"] is True, s["last_phase"]
    assert s["holder"] == 3 and s["handovers_completed"] == 2
    assert all(h["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N for h in s["relay"])


@pytest.mark.inprocess
def test_report_handover_of_a_relays_record_draws_it_and_tables_the_handovers(relay3, tmp_path):
    """``handover report handover DIR`` of a relay's ``--out`` directory: relay.png and relay.md with a row
    per hand-over; a directory that is no relay's record gets a one-line error naming it."""
    from handover.relay import relay_report, write_relay

    write_relay(tmp_path / "run", relay3.arrays, relay3.summary, RunConfig(arms=3, scenario="relay"))
    md = relay_report(tmp_path / "run" / "run.npz", tmp_path / "report").read_text()
    assert md.count("| arm ") == 2 and "| arm 2 -> arm 3 |" in md
    assert (tmp_path / "report" / "relay.png").is_file()
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="empty: no run.npz beside it"):
        relay_report(tmp_path / "empty", tmp_path / "report2")


@pytest.mark.inprocess
def test_a_relays_mcap_carries_its_arms_for_foxglove_and_the_view(relay3, tmp_path):
    """``handover simulate --scenario relay --out`` also writes run.mcap: its run configuration (three
    arms, so ``handover view`` builds them), a ground-truth object per tick with the scene's qpos, and
    the Foxglove scene whose transforms move all three arms."""
    from handover.tools.foxglove import TF_TOPIC
    from handover.tools.mcap.reader import iter_recorded, read_run_config
    from handover.tools.mcap.writer import SIM_TOPICS, write_relay_mcap

    run = RunConfig(arms=3, scenario="relay")
    counts = write_relay_mcap(tmp_path / "run.mcap", relay3.arrays, relay3.summary, run)
    assert read_run_config(tmp_path / "run.mcap") == run
    n = relay3.arrays["t_s"].size
    assert counts[SIM_TOPICS["ground_truth"]] == n and counts[TF_TOPIC] == (n + 2) // 3
    gt = next(r for r in iter_recorded(tmp_path / "run.mcap") if r.topic == SIM_TOPICS["ground_truth"]).obj
    assert len(gt["rho"]) == len(gt["holding"]) == 3 and len(gt["qpos"]) == relay3.arrays["qpos"].shape[1]
    frames = {t.child_frame_id for t in decode_with_file_schema(tmp_path / "run.mcap", TF_TOPIC)[0][1].transforms}
    assert {"arm1_link1", "arm2_link1", "arm3_link1"} <= frames and "arm4_link1" not in frames


@pytest.mark.inprocess
def test_a_relay_rides_through_a_camera_stall_in_its_first_handover():
    """A 0.5 s tip gap at 8 s (the flow moving the force from arm 1 to arm 2): the guard rides it through
    on the estimator's prediction, no safe state, and the relay completes below 4 N per hand-over."""
    from handover.relay import run_relay
    from handover.sim import SimConfig

    s = run_relay(SimConfig(RunConfig(arms=3, scenario="relay"), tip_gap_s=(8.0, 8.5))).summary
    assert s["completed"] is True, s["last_phase"]
    assert s["safe_state_events"] == 0
    assert s["relay"][0]["t_start"] < 8.0 < s["relay"][0]["t_done"]
    assert all(h["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N for h in s["relay"])
    assert s["tip_tracking"]["frames"] < 1419  # the stalled frames were never taken


@pytest.mark.unit
def test_the_relay_refuses_a_torque_delay_it_does_not_model():
    from handover.relay import run_relay
    from handover.sim import SimConfig

    with pytest.raises(ConfigError, match="no torque_delay_periods"):
        run_relay(SimConfig(RunConfig(arms=3, scenario="relay"), torque_delay_periods=2))


@pytest.mark.live
def test_the_live_relay_hands_along_three_arms_in_real_time(tmp_path):
    """``handover up --arms 3 --scenario relay``: the relay on the live rig (plant, vision and the controller
    as processes over Zenoh, real time): two hand-overs, each below the paper's bound, arm 3 the holder,
    the base 0.6 m and more along, no command of any arm refused; the run's recording carries the three
    arms (their grips in the ground truth, their links in the scene), and ``handover report handover``
    tables its hand-overs. (The standby's relay through a killed leader is measured by hand, not here: on
    this 2-vCPU host it took two controllers at ~0.5 of a core each, and when the host slowed the kill
    was taken for a stall: docs/switching.md.)"""
    from builders import run_up
    from mcap.reader import make_reader

    from handover.relay import relay_report
    from handover.tools.foxglove import TF_TOPIC

    shown = ("end", "relay", "camera_fps", "deadline_misses", "cpu_cores", "rejected", "tip_tracking")
    got = run_up(tmp_path, RunConfig(arms=3, scenario="relay"), shown=shown)
    assert got["end"] == "done" and got["completed"] is True
    assert [(h["from"], h["to"]) for h in got["relay"]] == [(1, 2), (2, 3)]
    assert all(h["completed"] and h["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N for h in got["relay"])
    assert got["holder"] == 3 and got["base_travel_m"] >= 0.6
    assert got["rejected"]["plant"] == 0 and got["rejected"]["controller"] == 0
    assert got["tip_tracking"]["frames"] > 1000 and got["tip_tracking"]["found_rate"] > 0.9
    with open(tmp_path / "run.mcap", "rb") as f:
        truth = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/eval/ground_truth"])]
    assert {len(gt["holding"]) for gt in truth} == {3} and truth[-1]["holding"] == [False, False, True]
    frames = {t.child_frame_id for t in decode_with_file_schema(tmp_path / "run.mcap", TF_TOPIC)[0][1].transforms}
    assert {"arm1_link1", "arm2_link1", "arm3_link1"} <= frames
    md = relay_report(tmp_path, tmp_path / "report").read_text()  # `handover report handover` of the live run
    assert "| arm 1 -> arm 2 |" in md and "| arm 2 -> arm 3 |" in md


@pytest.mark.unit
def test_the_plants_blend_of_three_arms_waits_for_every_arm_of_one_period():
    """The live relay's arbiter: period k's torques are applied only once all three arms' commands of k are
    in (arm 3's late: the held torques stay period k-1's for every arm), never a mix of two periods."""
    from builders import torque_command

    from services.plant.arbiter import Arbiter
    from services.plant.command_gate import TorquePair
    from shared.messages import PROCESS_EPOCH

    arms = (Arm.ARM1, Arm.ARM2, Arm.ARM3)
    arb = Arbiter(0.003, 100_000_000, 34, lambda a, b: "", n_arms=3)
    arb.start(PROCESS_EPOCH, 0, 0.0)
    pair = TorquePair(*(torque_command(a, 0, 0.0) for a in arms))
    for k in (0, 1):
        for a in arms[:2]:
            assert arb.admit("controller", torque_command(a, k, 10.0 * k + int(a)), k, 0) == ""
        if k == 0:
            assert arb.blend(pair.k) is None  # arm 3's command of period 0 is not in
        assert arb.admit("controller", torque_command(Arm.ARM3, k, 10.0 * k + 2), k, 0) == ""
        blend = arb.blend(pair.k)
        assert blend is not None and blend.k == k
        pair.take(blend)
        assert [float(t[0]) for t in pair.tau] == [10.0 * k, 10.0 * k + 1, 10.0 * k + 2]


@pytest.mark.unit
def test_a_grip_of_an_arm_the_rig_lacks_is_refused_and_a_reading_of_another_arm_count_is_dropped():
    """Bad input on the n-arm wire: the two-arm plant refuses arm 3's grip command (not executed), and the
    controller's period inbox of a three-arm rig refuses a two-arm reading (counted, the loop not released)."""
    import logging

    from services.controller.release import period_inbox
    from services.plant.period import PlantPeriod
    from shared.messages import GripCommand, JointState
    from shared.service_io import RejectCounter

    period = PlantPeriod(RunConfig(), lambda a, b: "")
    why = period.grip("controller", GripCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM3, close=True, request_id=1))
    assert "arm3 is not one of this rig's 2 arms" in why and period.last_grip is None
    rejects = RejectCounter(logging.getLogger("test"))
    inbox = period_inbox(None, rejects, None, n_arms=3)
    js = JointState(seq=0, t_sim_s=0.0, k=0, q=np.zeros((2, 6)), qd=np.zeros((2, 6)))
    with pytest.raises(Exception, match="2 arms' readings, this rig has 3"):
        inbox.check(js)


@pytest.mark.unit
def test_a_relay_standby_in_shadow_takes_the_leaders_grasp_and_release_as_its_own():
    """The standby's relay controller sees the plant's grips of the leader's requests: arm 2 closed while it
    tracks is its grasp (state grip, the lock point where the hand is: the next step holds), arm 1 opened
    while it holds is its release; a grip of an arm that is parked stays a grip fault."""
    from services.controller.build import build_controller, controller_config
    from services.controller.relay import GRIP, HOLD, PARKED, RELEASE, TRACK
    from shared.model_error import nominal_rig_params

    run = RunConfig(arms=3, scenario="relay")
    params = nominal_rig_params(run)
    home_q = np.zeros((3, 6))
    c = build_controller(params, run.scenario_spec, controller_config(run), home_q)
    c.states[:] = [HOLD, TRACK, PARKED]
    c._holding[:] = [True, False, False]
    c.follow_grips((True, True, False))
    assert c.states == [HOLD, GRIP, PARKED] and c.awaited_grip() == (Arm.ARM2, True)
    c.states[1] = HOLD
    c._holding[1] = True
    c.follow_grips((False, True, False))
    assert c.states == [RELEASE, HOLD, PARKED]
    assert c.grip_fault((False, True, True)) != ""  # arm 3 closed while parked: not followed, a fault


@pytest.mark.live
def test_the_relay_in_lockstep_over_zenoh_equals_the_in_process_relay(tmp_path):
    """``handover up --lockstep --arms 3 --scenario relay``: the plant, vision and the controller as processes
    over Zenoh, the plant advancing once every arm's command of a period is in, equals the in-process relay
    (``handover simulate --arms 3 --scenario relay``) to the last digit: each hand-over's times, internal
    force and tilt, the phase times, the tip updates. Every per-arm row of the wire (readings, torques,
    grips, states, truth) carries the third arm as the in-process run holds it."""
    from builders import run_up

    from handover.relay import run_relay
    from handover.sim import SimConfig

    run = RunConfig(arms=3, scenario="relay")
    expected = run_relay(SimConfig(run)).summary
    got = run_up(tmp_path, replace(run, lockstep=True), shown=("end", "relay", "phase_times_s"))
    assert got["end"] == "done" and got["completed"] is True and expected["completed"] is True
    assert got["relay"] == expected["relay"]
    for field in ("phase_times_s", "holder", "base_travel_m", "max_abs_theta_rad", "tip_updates", "safe_state_events"):
        assert got[field] == expected[field], field
