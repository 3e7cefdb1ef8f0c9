"""Latency margins of the sampled loop: torque-path delay and tip-estimate age.

Two linear models of one horizontal axis, both on the printed ``Sigma`` discretised at the control
period (ZOH, ``control.c2d``), with eq. 12 taken as the identity and ``d`` whole periods of delay in
the torque path (``u_applied[k] = u[k - d]``):

* **the paper's loop**: ``K`` on the true ``y = C x``; LTI, so it also has a frequency-domain delay
  margin (``min_i PM_i / w_i`` over the gain crossovers of ``L(z) = -K(z) G(z)``, frd method);
* **the rig's loop** (:class:`RigLoop`): what the controller runs, ``y = [r, r + 2 l theta_hat]``
  with ``theta_hat`` from the delay-compensating Kalman filter; periodic (the camera), so its
  stability is that of the monodromy matrix over one pattern, per tick
  (:func:`rig_spectral_radius`: ``rho(M)^(1/n)``); :func:`rig_tick` is tested against the
  estimator's own code to 1e-9.

The arms' own loops in the torque path (:func:`pd_loop_radius`) and the tip-age limit the guard
sets (:func:`tip_age_limit_s`) come with them. The derivations (re-filtering, the separation of
the tip age) and the measured margins: docs/timing.md, "Latency margin: predicted and measured".
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from shared.design import LinearController, discretise, spectral_radius
from shared.pendulum import LinearPlant, printed_plant

if TYPE_CHECKING:  # imported where used: python-control loads only for the margin searches
    import control as ct

THETA_COLUMN = 1
"""The state ``x = [r, theta, r_dot, theta_dot]``: theta is the only state ``y`` takes from the estimate."""


@dataclass(frozen=True)
class DelayMargin:
    """Frequency-domain delay margin of a sampled loop broken at the plant input.

    ``phase_margin_deg`` and ``crossover_rad_s`` of the gain crossover that bounds the delay;
    ``delay_s = PM / w`` (s) and ``delay_periods = delay_s / T_s``; ``stable_periods`` the largest
    whole number of periods strictly below it (the loop with ``d`` periods of delay is stable for
    ``d < delay_periods`` up to the first crossing); ``gain_margins`` the gain margins (ratio) at the
    phase crossovers, as python-control returns them.
    """

    phase_margin_deg: float
    crossover_rad_s: float
    delay_s: float
    delay_periods: float
    stable_periods: int
    gain_margins: tuple[float, ...]


def _delay_line(d: int, T_s: float) -> ct.TransferFunction:
    """``z^-d`` as a discrete python-control system (the identity for ``d = 0``)."""
    import control as ct

    if d < 0:
        raise ValueError(f"delay must be >= 0 periods, got {d}")
    return ct.tf([1.0], [1.0] + [0.0] * d, T_s)


def one_input(plant: LinearPlant, input_column: int = 0) -> LinearPlant:
    """The plant driven by one hand alone (column ``input_column`` of ``B``): the loop of one axis."""
    return LinearPlant(plant.A, plant.B[:, [input_column]], plant.C)


def paper_loop_radius(plant: LinearPlant, controller: LinearController, d: int) -> float:
    """Spectral radius of the paper's loop (``K`` on ``y = C x``) with ``d`` periods of torque delay.

    ``plant`` is one axis with one input (:func:`one_input`); closed with ``control.feedback``
    (positive: ``u = K y``) around ``G(z) z^-d``. ``d = 0`` is :func:`shared.design.closed_loop`.
    """
    import control as ct

    G = discretise(plant, controller.T_s)
    delayed = ct.series(_delay_line(d, controller.T_s), G)
    loop = ct.feedback(ct.ss(delayed), controller.as_statespace(), sign=1)
    return float(np.max(np.abs(loop.poles())))


def pd_loop_radius(kp: float, kd: float, T_s: float, d: int) -> float:
    """Spectral radius of a task-space PD loop through eq. 12 with ``d`` periods of torque delay.

    Eq. 12 as the identity makes each Cartesian axis of a free hand a double integrator of the
    commanded acceleration ``a = kp (p_ref - p) + kd (v_ref - v)`` (1/s^2, 1/s), sampled at ``T_s``
    (ZOH, ``control.c2d``) with position and velocity measured: the loop of the free arm's approach and
    tracking (``ControllerConfig.free_kp_lin``) and of the base's height and attitude PD.
    """
    import control as ct

    G = ct.c2d(ct.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], np.eye(2), np.zeros((2, 1))), T_s, method="zoh")
    gain = ct.ss(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)), [[-kp, -kd]], T_s)
    loop = ct.feedback(ct.ss(ct.series(_delay_line(d, T_s), G)), gain, sign=1)
    return float(np.max(np.abs(loop.poles())))


def delay_margin(plant: LinearPlant, controller: LinearController) -> DelayMargin:
    """Delay margin of the paper's loop broken at the plant input (see the module docstring).

    Raises ValueError if the loop has no gain crossover (no finite delay margin).
    """
    import control as ct

    G = discretise(plant, controller.T_s)
    L = -controller.as_statespace() * G  # negative-feedback convention of stability_margins
    # 'frd': crossings found on the frequency response; the polynomial method is inaccurate here (the
    # double integrator of r puts two poles of L on z = 1) and reports crossovers that are not there
    gm, pm, _, _, wgc, _ = ct.stability_margins(L, returnall=True, method="frd")
    pm = np.atleast_1d(np.asarray(pm, dtype=float))
    wgc = np.atleast_1d(np.asarray(wgc, dtype=float))
    keep = wgc > 0.0
    if not keep.any():
        raise ValueError("the loop has no gain crossover: no finite delay margin")
    # A phase margin is defined modulo 360 degrees; the delay turns the plot clockwise, so the angle
    # it must travel to reach -1 is PM taken in [0, 360).
    pm_rad = np.mod(np.radians(pm[keep]), 2.0 * np.pi)
    delays = pm_rad / wgc[keep]
    i = int(np.argmin(delays))
    tau = float(delays[i])
    periods = tau / controller.T_s
    return DelayMargin(
        phase_margin_deg=float(np.degrees(pm_rad[i])),
        crossover_rad_s=float(wgc[keep][i]),
        delay_s=tau,
        delay_periods=periods,
        stable_periods=int(math.ceil(periods) - 1),
        gain_margins=tuple(float(g) for g in np.atleast_1d(gm)),
    )


@dataclass(frozen=True)
class RigLoop:
    """The rig's loop of one horizontal axis, linear (see the module docstring).

    ``Ad`` (4, 4), ``Bd`` (4, 1): the plant at ``T_s``; ``C`` (2, 4) with ``y = [r, r + 2 l theta]``;
    ``K`` the controller; ``L1`` (4, 2) and ``L2`` (4, 1): the estimator's gains for ``z1 = H1 x``
    (``H1`` (2, 4), ``r`` and ``r_dot``) and for the tip ``C[1] x``; ``camera_every`` ticks per frame.
    """

    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    K: LinearController
    L1: np.ndarray
    H1: np.ndarray
    L2: np.ndarray
    camera_every: int

    @property
    def T_s(self) -> float:
        return self.K.T_s


def rig_loop(
    controller: LinearController,
    L1: np.ndarray,
    H1: np.ndarray,
    L2: np.ndarray,
    camera_every: int,
    plant: LinearPlant | None = None,
) -> RigLoop:
    """The rig's loop around ``plant`` (default: the printed Sigma, hand 1) at ``controller.T_s``.

    ``L1``, ``H1``, ``L2`` are the estimator's (``TipDelayEstimator.L1``, ``H_Z1``, ``L2``): the
    caller reads them from the estimator it runs, so the model is the filter the controller uses.
    """
    if camera_every < 1:
        raise ValueError(f"camera_every must be >= 1 tick, got {camera_every}")
    plant = one_input(printed_plant()) if plant is None else plant
    G = discretise(plant, controller.T_s)
    return RigLoop(
        np.asarray(G.A),
        np.asarray(G.B),
        np.asarray(plant.C),
        controller,
        np.asarray(L1),
        np.asarray(H1),
        np.asarray(L2).reshape(4, 1),
        int(camera_every),
    )


@dataclass(frozen=True)
class _Layout:
    """Slices of the rig loop's state vector (one axis).

    ``x`` plant (4); ``xk`` K's state; ``xot`` the on-time filter's posterior of the last tick (4);
    ``w`` the corrections of the tip estimates in flight, ``slots`` x 4 (capture ``c`` in slot
    ``c % slots``); ``up`` the input the filter predicts with (K's last output); ``q`` the torque
    delay line, ``q[j]`` = K's output ``j + 1`` ticks ago.
    """

    nk: int
    slots: int
    d: int

    @property
    def size(self) -> int:
        return 4 + self.nk + 4 + 4 * self.slots + 1 + self.d

    def sl(self, name: str, j: int = 0) -> slice:
        starts = {
            "x": 0,
            "xk": 4,
            "xot": 4 + self.nk,
            "w": 8 + self.nk,
            "up": 8 + self.nk + 4 * self.slots,
            "q": 9 + self.nk + 4 * self.slots,
        }
        width = {"x": 4, "xk": self.nk, "xot": 4, "w": 4, "up": 1, "q": self.d}[name]
        s = starts[name] + (4 * j if name == "w" else 0)
        return slice(s, s + width)


def _layout(loop: RigLoop, d: int, tip_delay_ticks: int) -> _Layout:
    if d < 0 or tip_delay_ticks < 0:
        raise ValueError(f"delays must be >= 0 ticks, got torque {d}, tip {tip_delay_ticks}")
    # capture c is in flight over ticks [c N, c N + m): floor(m / N) + 1 slots never collide
    return _Layout(loop.K.AK.shape[0], tip_delay_ticks // loop.camera_every + 1, d)


def rig_tick(loop: RigLoop, s: np.ndarray, k: int, d: int, tip_delay_ticks: int, tips: bool = True) -> np.ndarray:
    """One control tick ``k`` of the rig's loop: the state vector at ``t_k`` -> at ``t_{k+1}``.

    The order of :meth:`services.controller.controller.Controller.step` and :func:`handover.sim.run`:
    the filter predicts with the last output and corrects with ``z1`` of ``t_k``; a frame captured
    at ``t_k`` (``k % camera_every == 0``) is corrected into the on-time filter and is in flight
    until tick ``k + tip_delay_ticks``, when the estimator applies it (0: at once); ``K`` acts on
    ``y = [r, r + 2 l theta_hat]``; the plant advances under ``K``'s output of ``d`` ticks ago.
    ``tips`` False: no tip estimate at all (every one dropped), ``z1`` alone. Linear in ``s``:
    ``s`` (size,) or (size, n), states as columns (the identity gives the tick's matrix).
    """
    lay = _layout(loop, d, tip_delay_ticks)
    s2 = s.reshape(lay.size, -1)
    N, m = loop.camera_every, tip_delay_ticks
    x = s2[lay.sl("x")]
    out = np.zeros_like(s2)
    Phi = (np.eye(4) - loop.L1 @ loop.H1) @ loop.Ad  # predict, then correct with z1: the error's tick
    # (1) predict with the last output, correct with z1 = H1 x
    xot = (
        Phi @ s2[lay.sl("xot")] + (np.eye(4) - loop.L1 @ loop.H1) @ loop.Bd @ s2[lay.sl("up")] + loop.L1 @ (loop.H1 @ x)
    )
    w = [Phi @ s2[lay.sl("w", j)] for j in range(lay.slots)]
    if tips and k % N == 0:  # (2) a frame captured now: the on-time filter's correction ...
        correction = loop.L2 @ (loop.C[1:2] @ x - loop.C[1:2] @ xot)
        xot = xot + correction
        w[(k // N) % lay.slots] = -correction  # ... which the estimator applies m ticks later
    if tips and k - m >= 0 and (k - m) % N == 0:
        w[((k - m) // N) % lay.slots] = np.zeros_like(xot)
    x_hat = xot + sum(w)
    # (3) K on y = [r, r + 2 l theta_hat]
    y = loop.C[:, :1] @ x[:1] + loop.C[:, THETA_COLUMN : THETA_COLUMN + 1] @ x_hat[THETA_COLUMN : THETA_COLUMN + 1]
    K = loop.K
    xk = s2[lay.sl("xk")]
    u = K.CK @ xk + K.DK @ y
    # (4) the torque path: the plant gets K's output of d ticks ago
    q = s2[lay.sl("q")]
    applied = u if d == 0 else q[d - 1 : d]
    out[lay.sl("x")] = loop.Ad @ x + loop.Bd @ applied
    out[lay.sl("xk")] = K.AK @ xk + K.BK @ y
    out[lay.sl("xot")] = xot
    for j in range(lay.slots):
        out[lay.sl("w", j)] = w[j]
    out[lay.sl("up")] = u
    if d > 0:
        out[lay.sl("q")] = np.concatenate([u, q[: d - 1]])
    return out.reshape(s.shape)


def rig_state_size(loop: RigLoop, d: int, tip_delay_ticks: int) -> int:
    """Length of the state vector :func:`rig_tick` advances."""
    return _layout(loop, d, tip_delay_ticks).size


def rig_monodromy(loop: RigLoop, d: int, tip_delay_ticks: int, tips: bool = True) -> tuple[np.ndarray, int]:
    """The rig loop's transition matrix over one period of its pattern and that period (ticks).

    The pattern (frames every ``camera_every`` ticks, in-flight slots reused cyclically) repeats
    every ``camera_every * slots`` ticks; each tick's matrix is :func:`rig_tick` applied to the
    columns of the identity (the map is linear).
    """
    lay = _layout(loop, d, tip_delay_ticks)
    n = loop.camera_every * lay.slots
    M = np.eye(lay.size)
    for k in range(n):
        M = rig_tick(loop, M, k, d, tip_delay_ticks, tips)  # the tick's matrix times M
    return M, n


def rig_spectral_radius(loop: RigLoop, d: int, tip_delay_ticks: int, tips: bool = True) -> float:
    """Per-tick spectral radius ``rho(M)^(1/n)`` of the rig loop (< 1: asymptotically stable)."""
    M, n = rig_monodromy(loop, d, tip_delay_ticks, tips)
    return spectral_radius(M) ** (1.0 / n)


def largest_stable(radius_of_d: Callable[[int], float], d_max: int) -> int:
    """Largest ``d`` in ``0 .. d_max`` with ``radius_of_d(e) < 1`` for every ``e <= d``; -1 if ``d = 0``
    is unstable. Raises ValueError if ``d_max`` itself is still stable (the search did not bracket)."""
    for d in range(d_max + 1):
        if not radius_of_d(d) < 1.0:
            return d - 1
    raise ValueError(f"still stable at {d_max} periods of delay: raise d_max")


@dataclass(frozen=True)
class SearchResult:
    """The largest passing value of a search and what it evaluated, in order: ``(value, passed)``.

    ``largest`` is ``lo - 1`` when nothing passed; ``bracketed`` False when ``hi`` itself passed (the
    true limit may be beyond the range searched)."""

    largest: int
    bracketed: bool
    trials: tuple[tuple[int, bool], ...]


def largest_passing(
    passes: Callable[[int], bool], start: int, lo: int, hi: int, step: int = 1, resolution: int = 1
) -> SearchResult:
    """The largest integer ``n`` in ``[lo, hi]`` with ``passes(n)``, assuming ``passes`` holds up to a
    limit and fails beyond it (a delay margin: a longer delay never helps), in few evaluations.

    Starts at ``start`` (the prediction), walks away from it in doubling strides of ``step`` until the
    result changes, then bisects the bracket down to ``resolution``: an accurate prediction costs two
    evaluations. ``passes`` is called at most once per value. Deterministic.
    """
    if not lo <= start <= hi or step < 1 or resolution < 1:
        raise ValueError(
            f"need lo <= start <= hi, step >= 1, resolution >= 1; got {lo}, {start}, {hi}, {step}, {resolution}"
        )
    trials: dict[int, bool] = {}

    def ok(n: int) -> bool:
        if n not in trials:
            trials[n] = bool(passes(n))
        return trials[n]

    good, bad = lo - 1, hi + 1  # largest value known to pass, smallest known to fail
    stride = step
    if ok(start):
        good, n = start, start + stride
        while n < hi and ok(n):
            good, n, stride = n, n + 2 * stride, 2 * stride
        edge = min(n, hi)  # the first value that failed, or hi after running out of range
    else:
        bad, n = start, start - stride
        while n > lo and not ok(n):
            bad, n, stride = n, n - 2 * stride, 2 * stride
        edge = max(n, lo)
    if ok(edge):
        good = max(good, edge)
    else:
        bad = min(bad, edge)
    while bad - good > resolution and good >= lo and bad <= hi:
        mid = (good + bad) // 2
        if ok(mid):
            good = mid
        else:
            bad = mid
    return SearchResult(good, bad <= hi, tuple(trials.items()))


def tip_delay_ticks(latency_s: float, T_s: float) -> int:
    """Ticks from a frame's capture at ``t_k`` to the tick its estimate is applied at: the first tick at
    or after ``t_k + latency_s`` (:func:`handover.sim.run` delivers with a 1e-9 s tolerance)."""
    return max(0, math.ceil(latency_s / T_s - 1e-9 / T_s))


def tip_age_limit_s(
    theta_std_rad: np.ndarray, theta_std_max_rad: float, tip_stale_s: float, T_s: float, camera_every: int
) -> float:
    """The largest tip latency (s) at which the controller's guard never goes safe, in steady state.

    ``theta_std_rad[j]`` is the filter's predicted theta std ``j`` ticks after the newest capture
    applied (``TipDelayEstimator.theta_std_rad``). With a latency of ``m`` ticks the newest capture is
    ``m`` to ``m + camera_every - 1`` ticks old; the guard goes safe when the std there exceeds
    ``theta_std_max_rad`` or the age exceeds ``tip_stale_s``. Returns ``m_max T_s``.
    """
    std = np.asarray(theta_std_rad)
    ok = std <= theta_std_max_rad
    m = 0
    while True:
        j_last = m + camera_every - 1
        if j_last >= std.size or not ok[m : j_last + 1].all() or j_last * T_s > tip_stale_s:
            break
        m += 1
    if m == 0:
        raise ValueError("the guard goes safe even with tip estimates of age 0")
    return (m - 1) * T_s
