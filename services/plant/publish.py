"""The plant service's publications: each message built from the plant's state and put on its key (its
wiring row's publisher), with its sequence number and count. A mixin of the plant node
(``services.plant.service._PlantNode``), whose publishers and counters it uses."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from shared.arms import Arm
from shared.messages import GripStatus, GroundTruth, JointState, PlantFault, SceneState


class Publications:
    """The plant node's puts (see the module docstring)."""

    cfg: Any
    period: Any
    plant: Any
    states: Any
    k: int
    n: int
    seq: dict[str, int]
    counts: dict[str, int]
    loop: Any
    steps: int
    _samples: list
    _js_matched: bool
    pub_js: Any
    pub_period: Any
    pub_scene: Any
    pub_grip: list
    pub_gt: Any
    pub_fault: Any
    last_grip: list
    last_request_id: list

    if TYPE_CHECKING:

        @property
        def hold_state(self) -> tuple[bool, str]: ...

    def publish_period(self) -> None:
        """Real time: the reading of ``t_k`` (the period's last step) on ``period_state`` first, then,
        when ``joint_state`` has a subscriber, the period's readings in order on it (the last one as
        the same bytes); the sequence numbers count every reading, published or not."""
        samples, seq0 = self._samples, self.seq["js"]
        t, k, q, qd = samples[-1]
        payload = JointState(seq=seq0 + len(samples) - 1, t_sim_s=t, k=k, q=q, qd=qd).encode()
        self.loop.sent(self.k, time.monotonic_ns())
        self.pub_period.put(payload)
        self.counts["period_state"] += 1
        if self._js_matched:
            for i, (t, k, q, qd) in enumerate(samples[:-1]):
                self.pub_js.put(JointState(seq=seq0 + i, t_sim_s=t, k=k, q=q, qd=qd).encode())
            self.pub_js.put(payload)
            self.counts["joint_state"] += len(samples)
        self.seq["js"] += len(samples)
        samples.clear()

    def publish_joint_states(self) -> None:
        """Waiting and lockstep: this step's readings of both arms, encoded once: on ``joint_state`` while it
        has a subscriber, and at a period's first step the same bytes on ``period_state`` (the controller's
        key); the sequence numbers count every reading."""
        first = self.n % self.steps == 0
        if not first and not self._js_matched:  # no recorder: nothing to encode (the sequence counts it)
            self.seq["js"] += 1
            return
        payload = JointState(
            seq=self.seq["js"], t_sim_s=self.states[0].t_s, k=self.k, q=self.plant.last_q, qd=self.plant.last_qd
        ).encode()
        if first:
            self.loop.sent(self.k, time.monotonic_ns())
            self.pub_period.put(payload)
            self.counts["period_state"] += 1
        if self._js_matched:
            self.pub_js.put(payload)
            self.counts["joint_state"] += 1
        self.seq["js"] += 1

    def publish_scene(self) -> None:
        d = self.plant.data
        msg = SceneState(seq=self.seq["scene"], t_sim_s=float(d.time), qpos=d.qpos, qvel=d.qvel)
        self.pub_scene.put(msg.encode())
        self.seq["scene"] += 1
        self.counts["scene_state"] += 1

    def publish_grip_status(self, arm: Arm) -> None:
        closed = self.plant.grip_status()[arm]
        accepted, reason = self.last_grip[arm]
        msg = GripStatus(
            seq=self.seq["grip"],
            t_sim_s=float(self.plant.data.time),
            arm=arm,
            closed=closed,
            accepted=accepted,
            reason=reason,
            request_id=self.last_request_id[arm],
        )
        self.pub_grip[arm].put(msg.encode())
        self.seq["grip"] += 1

    def publish_ground_truth(self) -> None:
        """The ground truth now (and its eval row) on ``ground_truth``."""
        self.put_ground_truth(self.ground_truth_payload())

    def ground_truth_payload(self) -> bytes:
        """The encoded ground truth now (and its eval row): lockstep computes it while the controllers
        compute, and again when a grip of the period changed the welds."""
        gt = self.period.truth()
        msg = GroundTruth(
            seq=self.seq["gt"],
            t_sim_s=gt.t_s,
            p_W_base=gt.p_W_base,
            quat_W_base=gt.quat_W_base,
            theta=gt.theta_rad,
            theta_dot=gt.theta_dot_radps,
            p_W_tip=gt.p_W_tip,
            f_W_hand=gt.f_W_hand_on_base_N,
            tau_W_hand=gt.tau_W_hand_on_base_Nm,
        )
        return msg.encode()

    def put_ground_truth(self, payload: bytes) -> None:
        self.pub_gt.put(payload)
        self.seq["gt"] += 1
        self.counts["ground_truth"] += 1

    def publish_fault(self) -> None:
        """The :class:`~shared.messages.PlantFault` of :attr:`hold_state` on ``plant_fault`` (``plant/fault``)."""
        engaged, reason = self.hold_state
        msg = PlantFault(
            seq=self.seq["fault"],
            t_sim_s=float(self.plant.data.time),
            watchdog_engaged=engaged,
            lockstep=self.cfg.run.lockstep,
            reason=reason,
        )
        self.pub_fault.put(msg.encode())
        self.seq["fault"] += 1
