"""The controller's parts against theory: delay compensation (eq. 12 is tests/test_eq12.py)."""

from __future__ import annotations

import control
import numpy as np
import pytest

from services.controller.estimator import EstimatorConfig, TipDelayEstimator, zoh
from shared.pendulum import printed_plant

pytestmark = pytest.mark.unit

T_S = 0.003


def _simulate_axis(n_ticks: int, seed: int, skipped=lambda k: False):
    """Closed-loop sampled plant (printed Sigma) under a stabilising LQR, with a disturbance.

    In the periods ``k`` where ``skipped(k)`` the controller computes nothing and the plant runs
    on under the input of the period before (zero-order hold)."""
    plant = printed_plant()
    A, B = np.asarray(plant.A), np.asarray(plant.B)[:, :1]
    sysd = control.c2d(control.ss(A, B, np.eye(4), 0), T_S)
    K, _, _ = control.dlqr(sysd.A, sysd.B, np.diag([1000.0, 1, 1, 1]), 1.0)
    rng = np.random.default_rng(seed)
    x = np.array([0.0, 0.03, 0.0, 0.0])
    xs, us = [], []
    u = 0.0
    for k in range(n_ticks):
        if not skipped(k):
            u = float(-(K @ x)[0]) + rng.normal(0.0, 0.5)
        xs.append(x.copy())
        us.append(u)
        x = sysd.A @ x + sysd.B[:, 0] * u
    return plant, np.array(xs), np.array(us)


def test_zoh_is_python_controls_c2d_bit_for_bit():
    plant = printed_plant()
    A, B = np.asarray(plant.A), np.asarray(plant.B)[:, :1]
    sysd = control.c2d(control.ss(A, B, np.asarray(plant.C), np.zeros((2, 1))), T_S, method="zoh")
    Ad, Bd = zoh(A, B, T_S)
    assert np.array_equal(Ad, sysd.A) and np.array_equal(Bd, sysd.B)


@pytest.mark.parametrize("latency_ticks", [5, 8])
def test_delay_compensation_beats_treating_the_tip_as_current(latency_ticks):
    """Tip estimates 15-24 ms old: re-filtering at the capture tick estimates theta several times better."""
    plant, xs, us = _simulate_axis(900, seed=3)
    cfg = EstimatorConfig()
    errors = {}
    for compensate in (True, False):
        est = TipDelayEstimator(np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), T_S, cfg)
        err = []
        for k, (x, u) in enumerate(zip(xs, us)):
            r, rd = np.array([x[0], x[0]]), np.array([x[2], x[2]])
            if k == 0:
                est.reset(0.0, r, rd)
            else:
                est.step(k * T_S, r, rd)
            j = k - latency_ticks
            if j >= 0 and j % 6 == 0:
                tip = xs[j][0] + 0.8 * xs[j][1]
                t_c = j * T_S if compensate else k * T_S
                est.tip_update(t_c, np.array([tip, tip]))
            est.set_input(np.array([u, u]))
            if k > 300:
                err.append(est.theta[0] - x[1])
        errors[compensate] = float(np.sqrt(np.mean(np.square(err))))
    assert errors[True] < 1e-3  # rad, noise-free measurements
    assert errors[True] * 3.0 < errors[False]


def test_tip_older_than_the_buffer_is_rejected_and_counted():
    plant = printed_plant()
    est = TipDelayEstimator(
        np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), T_S, EstimatorConfig(buffer_len=16)
    )
    est.reset(0.0, np.zeros(2), np.zeros(2))
    for k in range(1, 40):
        est.step(k * T_S, np.zeros(2), np.zeros(2))
    assert est.tip_update(39 * T_S - 10 * T_S, np.array([0.001, 0.0]))
    assert not est.tip_update(39 * T_S - 20 * T_S, np.array([0.001, 0.0]))
    assert est.tip_rejected_stale == 1


def _theta_rms_with_gaps(honour_gaps: bool) -> float:
    """RMS theta error (rad) of the filter when one period in four is skipped, half of the tips
    captured in a skipped period; ``honour_gaps``: told the periods that elapsed, else one."""
    skipped = lambda k: k % 4 == 2  # noqa: E731
    plant, xs, us = _simulate_axis(900, seed=3, skipped=skipped)
    est = TipDelayEstimator(
        np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), T_S, EstimatorConfig()
    )
    latency_ticks, captured, err, k_prev = 8, [], [], 0
    for k, (x, u) in enumerate(zip(xs, us)):
        if k % 6 == 0:
            captured.append(k)  # the camera runs on whether the controller computes or not
        if skipped(k):
            continue
        r, rd = np.array([x[0], x[0]]), np.array([x[2], x[2]])
        if k == 0:
            est.reset(0.0, r, rd)
        else:
            est.step(k * T_S, r, rd, k - k_prev if honour_gaps else 1)
        assert est.t_s == k * T_S
        while captured and captured[0] + latency_ticks <= k:  # delivered, late if in a skipped period
            j = captured.pop(0)
            tip = xs[j][0] + 0.8 * xs[j][1]
            assert est.tip_update(j * T_S, np.array([tip, tip]))
        est.set_input(np.array([u, u]))
        k_prev = k
        if k > 300:
            err.append(est.theta[0] - x[1])
    return float(np.sqrt(np.mean(np.square(err))))


def test_estimator_predicts_over_skipped_periods():
    """Told the periods that elapsed, the filter tracks theta through the gaps (4.5e-6 rad rms,
    noise-free); counting each gap as one period it is some 70 times worse."""
    rms = _theta_rms_with_gaps(True)
    assert rms < 2e-5
    assert _theta_rms_with_gaps(False) > 10.0 * rms


def test_torque_encoder_gives_the_generic_encode_bytes():
    """The TorqueEncoder (shared/packers.py) packs what TorqueCommand(...).encode() packs, byte for byte."""
    from shared.arms import ARMS
    from shared.messages import TorqueCommand
    from shared.packers import TorqueEncoder

    tau = np.random.default_rng(1).normal(size=(2, 6)) * 30.0
    for seq, t_s, k, t_recv in ((0, 0.0, 0, 0), (17, 0.051, 17, 123456789012)):
        for arm, payload in zip(ARMS, TorqueEncoder().encode(seq, t_s, k, tau, t_recv)):
            msg = TorqueCommand.decode(payload)
            i = ARMS.index(arm)
            assert (msg.arm, msg.seq, msg.k, msg.t_recv_ns) == (arm, seq, k, t_recv)
            np.testing.assert_array_equal(msg.tau, tau[i])
            same = TorqueCommand(
                seq=seq, t_sim_s=t_s, t_mono_ns=msg.t_mono_ns, arm=arm, k=k, tau=tau[i], t_recv_ns=t_recv
            )
            assert same.encode() == payload


def test_message_packer_gives_the_generic_encode_bytes_of_a_controller_state():
    from shared.messages import ControllerState
    from shared.packers import MessagePacker

    rng = np.random.default_rng(3)
    fields = dict(
        seq=5,
        t_sim_s=0.123,
        k=41,
        phase="switch",
        rho=np.array([0.25, 0.75]),
        f_W_hand=rng.normal(size=(2, 3)),
        theta_hat=rng.normal(size=2) * 1e-2,
        p_W_base_hat=rng.normal(size=3),
        fault="",
    )
    packer = MessagePacker(ControllerState)
    for fault in ("", "tip estimate stale"):
        payload = packer.pack(**{**fields, "fault": fault})
        msg = ControllerState.decode(payload)
        assert ControllerState(**{**fields, "fault": fault}, t_mono_ns=msg.t_mono_ns).encode() == payload


@pytest.mark.parametrize("nk", [2, 3])
def test_float_K_and_estimator_steps_are_the_state_space_equations(nk):
    """The float arithmetic of the controller's K and of the estimator's predict/correct is the matrix
    form ``u = CK xc + DK y, xc' = AK xc + BK y`` (skipped periods: the last y held) and
    ``x' = Ad x + Bd u``, ``x'' = x' + L1 (z1 - H_Z1 x')``, to rounding (1e-12 relative). ``nk = 2``:
    the printed K (the written-out step); ``nk = 3``: a stable random K (the general loops)."""
    from services.controller.controller import _LinearK
    from services.controller.estimator import H_Z1
    from shared import design

    rng = np.random.default_rng(2)
    if nk == 2:
        K = design.paper_controller()
    else:
        K = design.LinearController(
            AK=0.3 * rng.normal(size=(nk, nk)),
            BK=rng.normal(size=(nk, 2)),
            CK=rng.normal(size=(1, nk)),
            DK=rng.normal(size=(1, 2)),
            T_s=T_S,
        )
    k_float = _LinearK(K)
    assert (k_float._G_flat is None) == (nk != 2)
    xc = np.zeros((nk, 2))
    y_held = np.zeros((2, 2))
    for j in range(50):
        n = 1 + (j % 3 == 2)
        y = rng.normal(size=(2, 2)) * 0.01
        for _ in range(n - 1):
            xc = K.AK @ xc + K.BK @ y_held
        u = (K.CK @ xc + K.DK @ y)[0]
        xc = K.AK @ xc + K.BK @ y
        y_held = y
        np.testing.assert_allclose(k_float.step(y, n), u, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(k_float.xc, xc, rtol=1e-12, atol=1e-15)

    plant = printed_plant()
    est = TipDelayEstimator(
        np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), T_S, EstimatorConfig()
    )
    x = np.zeros((4, 2))
    est.reset(0.0, x[0], x[2])
    for j in range(1, 50):
        u = rng.normal(size=2)
        est.set_input(u)
        z1 = rng.normal(size=(2, 2)) * 1e-3
        x = est.Ad @ x + est.Bd @ u[None, :]
        x = x + est.L1 @ (z1 - H_Z1 @ x)
        est.step(j * T_S, z1[0], z1[1])
        np.testing.assert_allclose(est.x, x, rtol=1e-12, atol=1e-15)


def test_rotation_blend_is_the_svd_polar_factor_of_the_weighted_sum():
    """RotationBlend's closed form equals U Vt of the SVD of w0 R0 + w1 R1, from the two hands'
    small disagreement (what the controller blends) to far-apart rotations; equal rotations give R0."""
    from scipy.spatial.transform import Rotation

    from services.controller.controller import RotationBlend

    rng = np.random.default_rng(7)
    blend, out = RotationBlend(), np.zeros((3, 3))
    for spread in (1e-6, 1e-3, 0.1, 1.0, 2.5):
        for _ in range(20):
            R0 = Rotation.random(random_state=rng).as_matrix()
            R1 = R0 @ Rotation.from_rotvec(rng.normal(size=3) * spread / np.sqrt(3.0)).as_matrix()
            w0, w1 = rng.uniform(0.0, 1.0, size=2)
            U, _, Vt = np.linalg.svd(w0 * R0 + w1 * R1)
            assert blend.polar(np.ascontiguousarray(R0), np.ascontiguousarray(R1), w0, w1, out) is out
            np.testing.assert_allclose(out, U @ Vt, rtol=0.0, atol=1e-12)
    R0 = Rotation.random(random_state=rng).as_matrix()
    np.testing.assert_array_equal(blend.polar(R0, R0.copy(), 0.3, 0.7, out), R0)
