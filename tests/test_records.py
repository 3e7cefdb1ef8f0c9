"""The typed record files between the services and the harness (shared/records.py): one writer and
one reader each, a round trip that keeps every field, and a clear error on a bad file."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from services.controller.tick_record import TickRecord
from shared.config import DEFAULTS, RunConfig
from shared.errors import RecordError
from shared.records import ControllerFacts, ControllerRecord, PlantEvalRecord
from shared.rt import TimingLog

pytestmark = pytest.mark.unit

START = {"t_sim_s": 0.0, "k": 0, "event": "start", "active": "controller", "active_epoch": 5, "standby": ""}
START = {**START, "standby_epoch": 0, "reason": "the start-up pair"}
FAILOVER = {**START, "t_sim_s": 3.0, "k": 1000, "event": "failover", "active": "standby", "active_epoch": 7}
FAILOVER = {**FAILOVER, "kind": "stall", "k_missing": 998, "k_takeover": -1, "reason": "stall: late"}
"""Two of the arbiter's event entries (its layout: :meth:`AuthorityEvent.as_dict`)."""

FACTS = ControllerFacts({"stabilise_1": 0.0, "done": 14.214}, 789, 2, 1, 2.11, 1, "tip estimate stale: x", "")


def _outputs(i: int) -> SimpleNamespace:
    return SimpleNamespace(
        tau=np.full((2, 6), i),
        rho=np.array([1.0 - i / 10, i / 10]),
        u_N=np.full(2, i),
        f_W_hand=np.full((2, 3), -i),
        theta_hat=np.full(2, 0.01 * i),
        p_W_base_hat=np.full(3, i),
        qdd_cmd=np.full((2, 6), 2 * i),
        phase="switch" if i else "stabilise_1",
        grip_request=None,
    )


def _controller_record(n: int = 4) -> ControllerRecord:
    ticks, timing = TickRecord(10), TimingLog(10)
    for i in range(n):
        ticks.append(i, i * 0.003, _outputs(i), (True, i > 1), 1.0 - i / 4)
        timing.record(i, 5.0 * i, 100.0 + i, 0.2, -1.0 if i == 0 else 20.0, i == 3)
    return ticks.to_record(
        timing,
        facts=FACTS,
        mode="real time",
        ticks=n,
        overruns=1,
        skipped=2,
        scheduling="SCHED_FIFO 80",
        tip_gate={"rejected_tip_epoch": 3},
        run=RunConfig(scenario="moving", seed=2),
    )


def _plant_record(n: int = 5) -> PlantEvalRecord:
    return PlantEvalRecord(
        qacc_meas=np.arange(n * 12, dtype=float).reshape(n, 2, 6),
        rtt_us=np.full(n, np.nan),
        residence_us=np.arange(n, dtype=float),
        uplink_us=np.ones(n),
        downlink_us=np.ones(n),
        applied_at=np.arange(n) - 1,
        clock_offset_ms=float("nan"),
        clock_offset_bound_us=12.5,
        step_tick=np.arange(3),
        step_lateness_us=np.ones(3),
        step_work_us=np.full(3, 40.0),
        shares=np.stack([np.ones(n), np.zeros(n)], axis=1),
        tau_applied=np.arange(n * 12, dtype=float).reshape(n, 2, 6) * 0.5,
        qpos=np.where(np.arange(n)[:, None] < n - 1, np.arange(n * 23, dtype=float).reshape(n, 23), np.nan),
        authority_events=(START, FAILOVER),
    )


def test_the_controller_record_keeps_every_field(tmp_path):
    rec = _controller_record()
    rec.save(tmp_path / "c.npz")
    got = ControllerRecord.load(tmp_path / "c.npz")
    assert got.n == 4 and got.facts == FACTS and got.run == RunConfig(scenario="moving", seed=2)
    assert (got.mode, got.ticks, got.overruns, got.skipped, got.scheduling) == ("real time", 4, 1, 2, "SCHED_FIFO 80")
    assert got.tip_gate == {"rejected_tip_epoch": 3}
    assert set(got.arrays()) == set(ControllerRecord.SHAPES) and len(ControllerRecord.SHAPES) == 12
    for name, a in rec.arrays().items():
        np.testing.assert_array_equal(got.arrays()[name], a, err_msg=name)
    assert got.outputs["f_W_hand"][2].tolist() == [[-2.0, -2.0, -2.0]] * 2 and got.outputs["tau"].shape == (4, 2, 6)
    assert got.phase.tolist() == ["stabilise_1", "switch", "switch", "switch"]
    assert got.holding[:, 1].tolist() == [False, False, True, True]
    assert got.share.tolist() == [1.0, 0.75, 0.5, 0.25]
    assert got.timing.tick.tolist() == [0, 1, 2, 3] and got.timing.overrun.tolist() == [False, False, False, True]
    assert got.timing.running.tolist() == [False, True, True, True]
    assert not list(tmp_path.glob("*.part.npz"))  # written atomically


def test_an_empty_controller_record_round_trips(tmp_path):
    rec = _controller_record(0)
    rec.save(tmp_path / "c.npz")
    got = ControllerRecord.load(tmp_path / "c.npz")
    assert got.n == 0 and got.outputs["tau"].shape == (0, 2, 6) and got.timing.tick.size == 0


def test_the_plant_record_keeps_every_field_and_its_nans(tmp_path):
    rec = _plant_record()
    rec.save(tmp_path / "p.npz")
    got = PlantEvalRecord.load(tmp_path / "p.npz")
    for name in (*PlantEvalRecord.PERIOD_SHAPES, *PlantEvalRecord.STEP_SHAPES):
        np.testing.assert_array_equal(getattr(got, name), getattr(rec, name), err_msg=name)
    assert np.isnan(got.clock_offset_ms) and got.clock_offset_bound_us == 12.5
    assert got.authority_events == rec.authority_events and got.shares.shape == (5, 2)
    start, failover = got.authority_events
    assert (failover.kind, failover.k_missing, failover.k_takeover, failover.swap_k0) == ("stall", 998, -1, None)
    assert [e.as_dict() for e in got.authority_events] == [START, FAILOVER]  # the arbiter's layout, kept
    assert (start.event, start.active_epoch, start.kind) == ("start", 5, "")


def test_a_plant_record_of_before_the_authority_fields_loads_with_nan_shares_and_no_events(tmp_path):
    _plant_record().save(tmp_path / "p.npz")
    arrays = dict(np.load(tmp_path / "p.npz"))
    meta = json.loads(str(arrays.pop("meta_json")))
    del arrays["shares"], arrays["tau_applied"], arrays["qpos"], meta["authority_events"]
    np.savez(tmp_path / "old.npz", **arrays, meta_json=np.array(json.dumps(meta)))
    got = PlantEvalRecord.load(tmp_path / "old.npz")
    assert got.shares.shape == (5, 2) and np.isnan(got.shares).all() and got.authority_events == ()
    assert got.tau_applied.shape == (5, 2, 6) and np.isnan(got.tau_applied).all()
    assert got.qpos.shape == (5, 0)  # no scene kept
    np.savez(tmp_path / "bad.npz", **arrays, meta_json=np.array(json.dumps({**meta, "authority_events": 3})))
    with pytest.raises(RecordError, match=r"PlantEvalRecord\.authority_events: expected a list of objects, got 3"):
        PlantEvalRecord.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "cols.npz", **arrays, shares=np.zeros((5, 3)), meta_json=np.array(json.dumps(meta)))
    with pytest.raises(RecordError, match=r"PlantEvalRecord\.shares: expected size 2 on axis 1"):
        PlantEvalRecord.load(tmp_path / "cols.npz")
    np.savez(tmp_path / "rows.npz", **arrays, qpos=np.zeros((4, 23)), meta_json=np.array(json.dumps(meta)))
    with pytest.raises(RecordError, match=r"PlantEvalRecord\.qpos: expected 5 rows"):
        PlantEvalRecord.load(tmp_path / "rows.npz")


def test_a_bad_file_says_what_is_wrong_with_it(tmp_path):
    not_npz = tmp_path / "text.npz"
    not_npz.write_text("hello")
    with pytest.raises(RecordError, match=r"text\.npz: cannot read a ControllerRecord file"):
        ControllerRecord.load(not_npz)
    with pytest.raises(RecordError, match="cannot read"):
        ControllerRecord.load(tmp_path / "absent.npz")
    _plant_record().save(tmp_path / "p.npz")
    with pytest.raises(RecordError, match="expected a ControllerRecord file of version 1, got 'PlantEvalRecord'"):
        ControllerRecord.load(tmp_path / "p.npz")
    arrays = dict(np.load(tmp_path / "p.npz"))
    meta = json.loads(str(arrays["meta_json"]))
    np.savez(tmp_path / "v2.npz", **{**arrays, "meta_json": np.array(json.dumps({**meta, "version": 2}))})
    with pytest.raises(RecordError, match="version 2"):
        PlantEvalRecord.load(tmp_path / "v2.npz")
    np.savez(tmp_path / "short.npz", **{n: a for n, a in arrays.items() if n != "uplink_us"})
    with pytest.raises(RecordError, match="PlantEvalRecord lacks uplink_us"):
        PlantEvalRecord.load(tmp_path / "short.npz")
    np.savez(tmp_path / "rows.npz", **{**arrays, "rtt_us": np.zeros(4)})
    with pytest.raises(RecordError, match=r"PlantEvalRecord\.rtt_us: expected 5 rows"):
        PlantEvalRecord.load(tmp_path / "rows.npz")


def test_a_controller_record_with_a_bad_field_names_it(tmp_path):
    _controller_record().save(tmp_path / "c.npz")
    arrays = dict(np.load(tmp_path / "c.npz"))
    meta = json.loads(str(arrays["meta_json"]))
    np.savez(tmp_path / "shape.npz", **{**arrays, "tau": np.zeros((4, 2, 7))})
    with pytest.raises(RecordError, match=r"ControllerRecord\.tau: expected size 6 on axis 2"):
        ControllerRecord.load(tmp_path / "shape.npz")
    bad_facts = {**meta, "facts": {**meta["facts"], "tip_updates": "789"}}
    np.savez(tmp_path / "facts.npz", **{**arrays, "meta_json": np.array(json.dumps(bad_facts))})
    with pytest.raises(RecordError, match=r"tip_updates: expected int, got str"):
        ControllerRecord.load(tmp_path / "facts.npz")
    bad_run = {**meta, "run": {**meta["run"], "period_ms": 3}}
    np.savez(tmp_path / "run.npz", **{**arrays, "meta_json": np.array(json.dumps(bad_run))})
    with pytest.raises(RecordError, match=r"ControllerRecord\.run: .*unknown setting\(s\) period_ms"):
        ControllerRecord.load(tmp_path / "run.npz")
    assert ControllerRecord.load(tmp_path / "c.npz").run.period_s == DEFAULTS.period_s


def test_every_producer_and_reader_of_the_tick_table_uses_its_names():
    """One column spec: the controller's outputs, its record, the file and the run's arrays name the
    same columns with the same per-tick shapes (no renamed copy anywhere)."""
    from dataclasses import fields

    from handover.metrics import RunRecord
    from services.controller.controller import ControllerOutputs
    from shared.records import OUTPUT_NAMES, TICK_OUTPUTS

    assert OUTPUT_NAMES == ("tau", "rho", "u_N", "f_W_hand", "theta_hat", "p_W_base_hat", "qdd_cmd")
    assert [c.shape_for(2) for c in TICK_OUTPUTS] == [(2, 6), (2,), (2,), (2, 3), (2,), (3,), (2, 6)]
    assert [c.shape_for(3) for c in TICK_OUTPUTS] == [(3, 6), (3,), (2,), (3, 3), (2,), (3,), (3, 6)]
    assert {f.name for f in fields(ControllerOutputs)} - {"grip_request", "phase"} == set(OUTPUT_NAMES)
    rec = _controller_record(3)
    for i in range(rec.n):  # the record keeps what each tick output, column by column
        for name in OUTPUT_NAMES:
            np.testing.assert_array_equal(rec.outputs[name][i], getattr(_outputs(i), name), err_msg=f"{name}[{i}]")
    run = RunRecord(3)
    for i in range(rec.n):
        run.append(float(rec.t_s[i]), rec.row(i), np.zeros(2), np.zeros(3), np.zeros((2, 3)), rec.holding[i])
    arrays = run.arrays()
    for name in OUTPUT_NAMES:
        np.testing.assert_array_equal(arrays[name], rec.outputs[name], err_msg=name)
    assert arrays["f_W_hand"][2].tolist() == [[-2.0, -2.0, -2.0]] * 2 and arrays["tau"][1, 0, 0] == 1.0
    assert arrays["phase"].tolist() == ["stabilise_1", "switch", "switch"]


def test_an_authority_event_of_a_bad_field_names_it(tmp_path):
    """The plant record's events are typed on load: a missing, unknown or mistyped field is a RecordError
    naming the file, the event and the field."""
    from shared.records import AuthorityEvent

    _plant_record().save(tmp_path / "p.npz")
    arrays = dict(np.load(tmp_path / "p.npz"))
    meta = json.loads(str(arrays.pop("meta_json")))
    bad = {
        "lacks": (
            {k: v for k, v in FAILOVER.items() if k != "active_epoch"},
            r"authority_events\[1\]: meta lacks active_epoch",
        ),
        "unknown": ({**FAILOVER, "k_misssing": 3}, r"authority_events\[1\]: unknown field\(s\) k_misssing"),
        "type": ({**FAILOVER, "k_takeover": "1002"}, r"authority_events\[1\]\.k_takeover: expected int, got str"),
    }
    for name, (event, match) in bad.items():
        np.savez(
            tmp_path / f"{name}.npz",
            **arrays,
            meta_json=np.array(json.dumps({**meta, "authority_events": [START, event]})),
        )
        with pytest.raises(RecordError, match=match):
            PlantEvalRecord.load(tmp_path / f"{name}.npz")
    assert AuthorityEvent.from_dict(FAILOVER).k_missing == 998 and AuthorityEvent.from_dict(START).k_missing is None
