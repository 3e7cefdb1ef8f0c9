"""The controller over skipped periods: a real-time loop that computes only the newest released
period hands :meth:`Controller.step` ticks more than one period apart; the DBF, the estimator and
``K`` must advance by the periods that elapsed (issue 12, "Headroom").

The inputs of one in-process hand-over (computed every period) are replayed through fresh
controllers: ``every`` sees every tick, ``gap`` misses one tick in the DBF's switch, ``naive`` misses
it too but is told that one period elapsed (the behaviour before the fix).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from handover import sim
from services.controller import controller as ctl
from services.controller.build import build_controller, controller_config
from shared import rig
from shared.config import RunConfig

pytestmark = pytest.mark.inprocess

RUN = sim.SimConfig(RunConfig(max_duration_s=9.6))
"""Far enough into the switch: two hands from 4.11 s, the flow from 4.61 s, rho_1 from 0.9 to 0.1
in the 5 s after (arm 1 lets go at 10.65 s)."""


@pytest.fixture(scope="module")
def recorded():
    """(inputs, torques, rho) of every tick of a closed-loop run computed every period."""
    rows = []
    step = ctl.Controller.step

    def recording_step(self, inp):
        out = step(self, inp)
        rows.append((copy.deepcopy(inp), out.tau.copy(), out.rho.copy()))
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ctl.Controller, "step", recording_step)
        sim.run(RUN)
    return rows


def _controller(first_inputs):
    return build_controller(
        rig.DEFAULT_PARAMS, RUN.run.scenario_spec, controller_config(RUN.run, RUN.controller), first_inputs.q
    )


def test_a_skipped_period_advances_rho_estimator_and_K_by_the_elapsed_time(recorded):
    rho = np.array([r[2] for r in recorded])
    # The gap: a camera capture tick with no estimate delivered at it (its own estimate arrives a few
    # ticks later and is applied in the skipped slot), where the flow moves rho fastest.
    candidates = [
        k
        for k in range(1, len(recorded) - 300)
        if k % RUN.run.camera_every_periods == 0 and recorded[k][0].tip_t_capture_s is None
    ]
    k_gap = max(candidates, key=lambda k: abs(rho[k + 1, 0] - rho[k, 0]))
    t_gap = recorded[k_gap][0].t_s
    assert any(r[0].tip_t_capture_s == t_gap for r in recorded[k_gap + 1 :])
    every, gap, naive = (_controller(recorded[0][0]) for _ in range(3))
    naive._periods_elapsed = lambda t: 1  # what step did before: one period per computed tick
    missed = None  # the z1 correction the every-period estimator applies at the gap (4, 2)
    for k, (inp, tau, _) in enumerate(recorded):
        if k == k_gap:
            est = copy.deepcopy(every.estimator)
            prior = est._predict(est.xf, est._u[est._k % est.config.buffer_len])
        out_every = every.step(inp)
        if k == k_gap:  # the z1 of the gap tick is in the newest slot once every has stepped
            z1 = every.estimator._z1[every.estimator._k % every.estimator.config.buffer_len]
            missed = np.array(est._correct(prior, z1)) - np.array(prior)
        assert np.array_equal(out_every.tau, tau), k  # no gap: the closed-loop run, bit for bit
        if k == k_gap:
            K_before = gap._K.copy()  # K's state and held input after tick k_gap - 1
            continue
        out_gap, out_naive = gap.step(inp), naive.step(inp)
        if k == k_gap + 1:
            assert every.phase == ctl.SWITCH
            assert (gap.skipped_periods, every.skipped_periods) == (1, 0)
            # the DBF took both periods' steps: rho as if computed every period; the naive one lags
            # one flow step (here 1.6e-3)
            np.testing.assert_allclose(out_gap.rho, out_every.rho, rtol=0.0, atol=1e-15)
            assert abs(out_naive.rho[0] - out_every.rho[0]) > 1e-4
            # the estimator is at this tick's time, its state predicted over both periods: r and
            # theta off by no more than the one z1 correction it missed at the gap, carried one period
            # and corrected again, (I - L1 H) Ad c: 0.97 of the correction c here (2.9e-5 m, 5.8e-5 rad;
            # its size depends on the run's noise). The naive estimator's r and theta can land as close
            # by chance (r 2e-6 m here): the flow above and the torques below show its lag.
            assert gap.estimator.t_s == every.estimator.t_s == inp.t_s
            dx = np.abs(gap.estimator.x - every.estimator.x).max(axis=1)
            bound = np.abs(missed).max(axis=1)
            assert dx[0] <= 1.25 * bound[0] and dx[1] <= 1.25 * bound[1]
            # K's state: one update over the skipped period under the input held from tick
            # k_gap - 1 (zero-order hold), then this tick's; replayed on the state K had before the
            # gap, with the input K took at this tick. The skipped update moves the state by 2.5e-3
            # here; the rest is rounding.
            K_ref = K_before.copy()
            K_ref.step_floats(K_before._y_held)
            assert np.abs(K_ref.xc - K_before.xc).max() > 1e-4
            u_ref = K_ref.step_floats(gap._K._y_held)
            np.testing.assert_allclose(gap._K.xc, K_ref.xc, rtol=0.0, atol=1e-12)
            np.testing.assert_allclose(out_gap.u_N, u_ref, rtol=0.0, atol=1e-12)  # N
    # ~1 s later (the tip captured in the skipped period applied in its own slot): the gapped run
    # has converged onto the every-period one (4e-10 here), the naive one has not (rho off by 5.5e-4)
    assert gap.estimator.tip_updates == every.estimator.tip_updates and gap.estimator.tip_rejected_stale == 0
    np.testing.assert_allclose(gap.estimator.x, every.estimator.x, rtol=0.0, atol=1e-8)
    np.testing.assert_allclose(out_gap.rho, out_every.rho, rtol=0.0, atol=1e-15)
    np.testing.assert_allclose(out_gap.tau, out_every.tau, rtol=0.0, atol=1e-5)  # N m; 5e-7 here
    assert np.abs(out_naive.rho - out_every.rho).max() > 1e-4
    assert np.abs(out_naive.tau - out_every.tau).max() > 1e-3  # N m; 6e-3 here
