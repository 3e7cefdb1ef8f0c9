"""Latency margins (issue 11): the linear loop models against the controller's code and against
theory, the search for the measured limits, and the estimator's tip buffer."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from handover import sim
from services.controller.build import controller_config
from services.controller.controller import ControllerConfig, _LinearK
from services.controller.estimator import H_Z1, EstimatorConfig, TipDelayEstimator, buffer_len_covering
from services.controller.guard import THETA_STD_MAX_RAD
from shared import design, margin
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError
from shared.pendulum import printed_plant

T_S = DEFAULTS.period_s
CAMERA_EVERY = 6
DESIGNS = {"paper": design.paper_controller, "redesign": design.redesign_controller}


@pytest.fixture(scope="module")
def estimator() -> TipDelayEstimator:
    plant = printed_plant()
    return TipDelayEstimator(
        np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), T_S, EstimatorConfig()
    )


@pytest.fixture(scope="module", params=sorted(DESIGNS))
def loop(request, estimator) -> margin.RigLoop:
    return margin.rig_loop(DESIGNS[request.param](), estimator.L1, H_Z1, estimator.L2, CAMERA_EVERY)


@pytest.mark.unit
@pytest.mark.parametrize("d, m", [(0, 0), (3, 7), (1, 13)])
def test_rig_tick_is_the_controllers_estimator_and_K(estimator, d, m):
    """The model's tick reproduces the controller's own TipDelayEstimator (re-filtering at the capture
    tick) and K, around the linear plant with a d-period torque delay and tips m ticks late, to 1e-9."""
    K = design.paper_controller()
    loop = margin.rig_loop(K, estimator.L1, H_Z1, estimator.L2, CAMERA_EVERY)
    plant = printed_plant()
    est = TipDelayEstimator(
        np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), T_S, EstimatorConfig()
    )
    k_ctl = _LinearK(K)
    Ad, Bd = loop.Ad, loop.Bd[:, 0]
    x = np.array([[0.01, -0.02], [0.02, 0.01], [0.0, 0.05], [-0.1, 0.0]])  # (4, 2): the axes as columns
    captured: deque = deque()
    line: deque = deque(maxlen=d + 1)
    xs, us = [], []
    n_ticks = 240
    for k in range(n_ticks):
        if k == 0:
            est.reset(0.0, x[0], x[2])
        else:
            est.step(k * T_S, x[0], x[2])
        if k % CAMERA_EVERY == 0 and k > 0:  # the model's first capture is at tick 6 (it starts at tick 1)
            captured.append((k, loop.C[1] @ x))
        while captured and captured[0][0] + m <= k:
            j, tip = captured.popleft()
            assert est.tip_update(j * T_S, tip)
        y = np.stack([x[0], x[0] + loop.C[1, 1] * est.x[1]])
        u = k_ctl.step(y).copy()
        est.set_input(u)
        line.append(u)
        xs.append(x.copy())
        us.append(u)
        x = Ad @ x + np.outer(Bd, line[0])
    # the model from tick 1, its state taken from the code's after tick 0 (the reset)
    for axis in range(2):
        lay = margin._layout(loop, d, m)
        s = np.zeros(lay.size)
        s[lay.sl("x")] = xs[1][:, axis]
        s[lay.sl("xk")] = margin_xk_after_first(K, xs[0][:, axis], est_reset_theta=0.0, C=loop.C)
        s[lay.sl("xot")] = [xs[0][0, axis], 0.0, xs[0][2, axis], 0.0]
        s[lay.sl("up")] = us[0][axis]
        s[lay.sl("q")] = us[0][axis]
        for k in range(1, n_ticks):
            np.testing.assert_allclose(s[lay.sl("x")], xs[k][:, axis], rtol=0, atol=1e-9, err_msg=f"x, tick {k}")
            s = margin.rig_tick(loop, s, k, d, m)
            np.testing.assert_allclose(s[lay.sl("up")], us[k][axis], rtol=0, atol=1e-9, err_msg=f"u, tick {k}")
    assert np.abs(np.array(us)).max() > 0.1  # the loop did act


def margin_xk_after_first(K, x0, est_reset_theta, C):
    """K's state after its first step, on ``y = [r, r + 2 l theta_hat]`` with the reset estimate."""
    y = np.array([x0[0], x0[0] + C[1, 1] * est_reset_theta])
    return K.BK @ y  # xk starts at 0


@pytest.mark.unit
@pytest.mark.parametrize("name", sorted(DESIGNS))
def test_delay_margin_agrees_with_the_eigenvalue_count(name):
    """The frequency-domain delay margin of the paper's loop, in periods, bounds the delays whose sampled
    loop is stable: the largest stable d is the largest whole number below it. The margin is not within
    0.05 periods of a whole number here, so the comparison is exact, not a rounding tie."""
    K = DESIGNS[name]()
    plant = margin.one_input(printed_plant())
    dm = margin.delay_margin(plant, K)
    assert abs(dm.delay_periods - round(dm.delay_periods)) > 0.05
    assert dm.delay_s == pytest.approx(np.radians(dm.phase_margin_deg) / dm.crossover_rad_s, rel=1e-12)
    d_stable = margin.largest_stable(lambda d: margin.paper_loop_radius(plant, K, d), 40)
    assert d_stable == dm.stable_periods == int(np.floor(dm.delay_periods))
    # the single gain crossover: |L| = 1 there (the python-control frequency response)
    L = -K.as_statespace() * design.discretise(plant, T_S)
    assert abs(L(np.exp(1j * dm.crossover_rad_s * T_S))) == pytest.approx(1.0, abs=1e-3)


@pytest.mark.unit
def test_paper_loop_without_delay_is_the_design_modules_closed_loop():
    for make in DESIGNS.values():
        K = make()
        r0 = design.spectral_radius(design.closed_loop(printed_plant(), K))
        assert margin.paper_loop_radius(margin.one_input(printed_plant()), K, 0) == pytest.approx(r0, abs=1e-9)


@pytest.mark.unit
def test_rig_loop_is_stable_without_delay_and_unstable_with_a_long_one(loop):
    assert margin.rig_spectral_radius(loop, 0, 7) < 1.0
    assert margin.rig_spectral_radius(loop, 25, 7) > 1.0


@pytest.mark.unit
def test_the_tip_age_does_not_move_the_rig_loops_eigenvalues(loop):
    """Separation: re-filtering is exact in the linear model, so the loop's spectral radius is the same
    for any tip age the buffer covers (the on-time loop's); without any tip estimate the z1-only filter
    does not hold the pendulum."""
    radii = [margin.rig_spectral_radius(loop, 0, m) for m in (0, 7, 40, 150)]
    np.testing.assert_allclose(radii, radii[0], rtol=0, atol=1e-9)
    assert radii[0] == pytest.approx(design.spectral_radius(design.closed_loop(printed_plant(), loop.K)), abs=1e-9)
    assert margin.rig_spectral_radius(loop, 0, 7, tips=False) > 1.0


@pytest.mark.unit
def test_tip_age_limit_from_a_synthetic_table():
    std = np.array([0.01, 0.01, 0.02, 0.02, 0.03, 0.04])
    # camera every 2 ticks: latency m ticks sees ages m and m + 1; ok up to age 3 (0.02)
    assert margin.tip_age_limit_s(std, 0.025, 10.0, 1.0, 2) == pytest.approx(2.0)
    assert margin.tip_age_limit_s(std, 0.025, 2.0, 1.0, 2) == pytest.approx(1.0)  # the age cap acts first
    with pytest.raises(ValueError):
        margin.tip_age_limit_s(std, 0.005, 10.0, 1.0, 2)


@pytest.mark.unit
def test_tip_age_limit_of_the_controllers_guard(estimator):
    limit = margin.tip_age_limit_s(estimator.theta_std_rad, THETA_STD_MAX_RAD, 0.8, T_S, CAMERA_EVERY)
    m = round(limit / T_S)
    std = estimator.theta_std_rad
    assert std[m + CAMERA_EVERY - 1] <= THETA_STD_MAX_RAD < std[m + CAMERA_EVERY]
    assert 0.5 < limit < 0.7  # the guard's docstring: ~600 ms of ride-through


@pytest.mark.unit
@pytest.mark.parametrize("limit", [-3, 0, 4, 15, 16, 39, 40, 60])
@pytest.mark.parametrize("start", [0, 15, 40])
def test_largest_passing_finds_the_limit_and_calls_each_value_once(limit, start):
    calls = []

    def passes(n):
        calls.append(n)
        return n <= limit

    r = margin.largest_passing(passes, start, 0, 40)
    assert r.largest == min(max(limit, -1), 40)
    assert r.bracketed == (limit < 40)
    assert len(calls) == len(set(calls)) == len(r.trials) <= 12


@pytest.mark.unit
def test_largest_passing_costs_two_runs_when_the_prediction_is_right():
    r = margin.largest_passing(lambda n: n <= 15, 15, 0, 40)
    assert r.largest == 15 and [n for n, _ in r.trials] == [15, 16]


@pytest.mark.unit
def test_largest_passing_stops_at_the_resolution():
    r = margin.largest_passing(lambda n: n <= 100, 15, 0, 200, step=10, resolution=5)
    passed = [n for n, ok in r.trials if ok]
    failed = [n for n, ok in r.trials if not ok]
    assert r.largest == max(passed) and 0 <= min(failed) - r.largest <= 5 and r.largest <= 100


@pytest.mark.unit
def test_the_tip_buffer_covers_the_guards_oldest_tip_estimate():
    """The controller's buffer keeps every estimate up to tip_stale_s old (the oldest the guard accepts):
    one tip_stale_s old is applied, one a period older than the buffer is dropped and counted."""
    for run in (
        RunConfig(),
        RunConfig(tip_stale_s=1.5, tip_latency_s=1.2),
        RunConfig(design="redesign", period_s=0.004),
    ):
        cfg = controller_config(run)
        n = cfg.estimator.buffer_len
        assert n >= buffer_len_covering(run.tip_stale_s, run.period_s) >= run.tip_stale_s / run.period_s + 1
        plant = printed_plant()
        est = TipDelayEstimator(
            np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), run.period_s, cfg.estimator
        )
        est.reset(0.0, np.zeros(2), np.zeros(2))
        k_now = 2 * n
        for k in range(1, k_now + 1):
            est.step(k * run.period_s, np.zeros(2), np.zeros(2))
        t_now = k_now * run.period_s
        assert est.tip_update(t_now - run.tip_stale_s, np.array([0.001, 0.0]))
        assert not est.tip_update(t_now - n * run.period_s, np.array([0.001, 0.0]))
        assert est.tip_rejected_stale == 1
    # an explicitly longer buffer is kept
    longer = ControllerConfig(estimator=replace(EstimatorConfig(), buffer_len=1000))
    assert controller_config(RunConfig(), longer).estimator.buffer_len == 1000


@pytest.mark.unit
def test_a_tip_latency_beyond_the_guards_age_limit_is_refused():
    with pytest.raises(ConfigError, match="tip_latency_s .* must be below tip_stale_s .*raise tip_stale_s"):
        RunConfig(tip_latency_s=0.8)
    assert RunConfig(tip_latency_s=0.79).tip_latency_s == 0.79


@pytest.mark.unit
def test_the_torque_delay_line_applies_the_command_of_d_periods_ago():
    line = sim.TorqueDelayLine(2)
    applied = [line.push(T_S * k, np.full((2, 6), float(k))) for k in range(6)]
    assert [t for t, _ in applied] == pytest.approx([0.0, 0.0, 0.0, T_S, 2 * T_S, 3 * T_S])
    assert [float(tau[0, 0]) for _, tau in applied] == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]
    with pytest.raises(ConfigError, match="torque_delay_periods"):
        sim.SimConfig(torque_delay_periods=-1)


@pytest.mark.inprocess
def test_the_issues_190_ms_tip_latency_is_applied_not_dropped():
    """The issue's case: tip estimates 190 ms old were older than the 192 ms buffer (63 ticks back) and
    all dropped, silently, and the pendulum fell within a second. Now they are applied, none dropped,
    and the summary says so."""
    summary = sim.run(sim.SimConfig(RunConfig(tip_latency_s=0.19, max_duration_s=1.5))).summary
    assert summary["tip_updates"] > 60 and summary["tip_rejected_stale"] == 0
    assert summary["fallen"] is False and summary["max_abs_theta_rad"] < 0.1


@pytest.mark.unit
def test_the_free_arms_pd_loop_has_the_continuous_delay_margin_roughly():
    """The free arm's task-space PD (400 1/s^2, 40 1/s) through eq. 12 = I: a double integrator whose
    continuous delay margin is PM / w_c = 76.4 deg / 41.2 rad/s = 32.4 ms = 10.8 periods; sampled with
    a zero-order hold (about half a period more lag) the last stable delay is 10 periods."""
    radii = [margin.pd_loop_radius(400.0, 40.0, T_S, d) for d in range(14)]
    assert margin.largest_stable(lambda d: radii[d], 13) == 10
    assert radii[0] < radii[5] < radii[10] < 1.0 < radii[11]


@pytest.mark.unit
def test_handover_margin_json_predicts_and_measures_with_a_stand_in_hand_over(monkeypatch, capsys):
    """The command's wiring, cheaply: the prediction as computed above, and the measured searches
    driven by a stand-in for handover.sim.run that passes up to 7 periods of torque delay and 300 ms
    of tip latency (real runs cost seconds each; `handover margin` itself is the measurement)."""
    import json

    from handover import cli

    calls = []

    def stand_in(config, progress=None):
        calls.append(config)
        ok = config.torque_delay_periods <= 7 and config.run.tip_latency_s <= 0.300 + 1e-9
        assert config.run.max_duration_s == 20.0 and config.run.design == "paper"
        summary = {
            "completed": ok,
            "max_internal_force_N": 1.0 if ok else 5.0,
            "fallen": False,
            "phase_times": {"done": 14.0},
            "last_fault": "",
            "tip_rejected_stale": 0,
        }
        return sim.SimResult(summary, {}, 0.0)

    monkeypatch.setattr(sim, "run", stand_in)
    assert cli.main(["margin", "--design", "paper", "--json", "--quiet", "--tip-step-ms", "30"]) == 0
    out = json.loads(capsys.readouterr().out)["designs"]["paper"]
    assert out["torque_delay_periods"] == {"predicted": 15, "measured": 7}
    assert out["tip_age_ms"]["predicted"] == pytest.approx(585.0)
    # 30 ms steps from the prediction: the largest passing latency found within one step of 300 ms
    assert 270.0 <= out["tip_age_ms"]["measured"] <= 300.0
    assert out["delay_margin"]["delay_periods"] == pytest.approx(15.81, abs=0.01)
    assert out["prediction"]["torque_delay_pd_loops_periods"]["free_arm_pd"] == 10
    assert (
        len(calls)
        == len(out["measurement"]["trials"]["torque_delay_periods"]) + len(out["measurement"]["trials"]["tip_age_ms"])
        <= 14
    )


@pytest.mark.unit
def test_handover_margin_refuses_an_unknown_design(capsys):
    from handover import cli

    assert cli.main(["margin", "--design", "other", "--no-measure"]) == 2
    assert "--design must be one of" in capsys.readouterr().err


@pytest.mark.unit
def test_handover_margin_predicts_the_redesign_at_another_period_and_refuses_the_paper_there(capsys):
    import json

    from handover import cli

    assert cli.main(["margin", "--design", "redesign", "--period-s", "0.004", "--no-measure", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    got = out["designs"]["redesign"]
    assert out["period_s"] == 0.004 and got["torque_delay_periods"]["measured"] is None
    # at 4 ms the same ~49 ms of delay margin is fewer periods; the rig loop's count is its floor here too
    assert got["torque_delay_periods"]["predicted"] == int(got["delay_margin"]["delay_periods"])
    assert cli.main(["margin", "--period-s", "0.004", "--no-measure"]) == 2
    assert "use design 'redesign'" in capsys.readouterr().err
