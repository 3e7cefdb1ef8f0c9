"""Timing of :meth:`Controller.step` alone, over the inputs of a recorded hand-over.

The inputs of one in-process hand-over (:func:`handover.sim.run`, default run settings)
are recorded once to an ``.npz`` file; every measurement then replays them through a
fresh controller, so two versions of the controller see exactly the same ticks:

Every step is timed in thread CPU time (the figure to compare on a shared host) and in wall time:

* ``hot``: the steps back to back (``--hot-repeats`` passes over the whole run);
* ``paced``: ``--pace-ms`` of sleep between steps, as in the 3 ms loop, where the vCPU
  halts while idle and the code after the sleep runs on cold caches;
* ``loop``: the controller service's own work around the step per tick, in thread CPU time
  (decode of the period message, the torque publication, the bookkeeping);
* ``alloc``: with ``tracemalloc`` on, the peak of traced memory above the level before the
  step (bytes; numpy's array buffers are traced), and the bytes still held after it.

``--against REF`` also measures the controller of git revision ``REF`` (exported with
``git archive`` into a temporary directory, run by a subprocess of this script on the same
recorded inputs) and prints new/old ratios of the medians and the largest torque difference
between the two. Each version runs ``--rounds`` times, alternating old and new, so that the
load of a shared machine weighs on both alike; a figure is the median over the rounds, with
the range of the rounds' medians.

    PYTHONPATH=. MUJOCO_GL=egl .venv/bin/python bench/bench_controller.py --against HEAD
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
from bench_speed import write_json

ROOT = Path(__file__).resolve().parents[1]


def _import_root(code_root: Path) -> None:
    """Import the controller from ``code_root`` (this checkout or an exported revision)."""
    sys.path.insert(0, str(code_root))


def record_inputs(path: Path) -> None:
    """Run the default hand-over in process and save every controller input to ``path`` (.npz)."""
    from handover import sim
    from services.controller import controller as ctl

    rows: list[Any] = []
    step = ctl.Controller.step

    def recording_step(self, inp):
        rows.append(
            (
                inp.t_s,
                inp.q.copy(),
                inp.qd.copy(),
                inp.grip_closed,
                inp.tip_t_capture_s,
                None if inp.p_W_tip_xy is None else np.array(inp.p_W_tip_xy),
            )
        )
        return step(self, inp)

    ctl.Controller.step = recording_step
    try:
        sim.run(sim.SimConfig())
    finally:
        ctl.Controller.step = step
    has_tip = np.array([r[4] is not None and r[5] is not None for r in rows])
    np.savez(
        path,
        t_s=np.array([r[0] for r in rows]),
        q=np.array([r[1] for r in rows]),
        qd=np.array([r[2] for r in rows]),
        grip=np.array([r[3] for r in rows], dtype=bool),
        tip_t=np.array([r[4] if h else np.nan for r, h in zip(rows, has_tip)]),
        tip_xy=np.array([r[5] if h else (np.nan, np.nan) for r, h in zip(rows, has_tip)]),
        has_tip=has_tip,
    )


def _inputs(path: Path) -> list:
    """The recorded ticks as ControllerInputs (built before timing: building is not the step's cost)."""
    from services.controller.controller import ControllerInputs

    with np.load(path) as npz:  # every access of an NpzFile item reads the whole array again: once each
        d = {name: npz[name] for name in npz.files}
    return [
        ControllerInputs(
            float(d["t_s"][k]),
            d["q"][k],
            d["qd"][k],
            (bool(d["grip"][k, 0]), bool(d["grip"][k, 1])),
            float(d["tip_t"][k]) if d["has_tip"][k] else None,
            d["tip_xy"][k] if d["has_tip"][k] else None,
        )
        for k in range(len(d["t_s"]))
    ]


def _controller(first):
    """A fresh controller of the default run (the arms' home configuration: the first tick's q)."""
    from handover.sim import SimConfig
    from services.controller.build import build_controller, controller_config
    from shared import rig

    cfg = SimConfig()
    return build_controller(
        rig.DEFAULT_PARAMS, cfg.run.scenario_spec, controller_config(cfg.run, cfg.controller), first.q
    )


def _pass(inputs: list, pace_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One replay: per-step wall time and thread CPU time (us) and the torques (n, 2, 6).

    The CPU time (``CLOCK_THREAD_CPUTIME_ID``) is the figure to compare on a shared host: it leaves
    out the time the thread was preempted, which the wall time of a loaded machine is full of.
    """
    ctrl = _controller(inputs[0])
    dt_us = np.empty(len(inputs))
    cpu_us = np.empty(len(inputs))
    tau = np.empty((len(inputs), 2, 6))
    gc.collect()
    gc.freeze()  # as the controller service does (shared.rt.freeze_gc)
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    for k, inp in enumerate(inputs):
        if pace_s > 0.0:
            time.sleep(pace_s)
        c0, t0 = cpu_clock(), clock()
        out = ctrl.step(inp)
        t1, c1 = clock(), cpu_clock()
        dt_us[k] = (t1 - t0) * 1e-3
        cpu_us[k] = (c1 - c0) * 1e-3
        tau[k] = out.tau
    gc.unfreeze()
    return dt_us, cpu_us, tau


def _allocations(inputs: list) -> dict[str, float]:
    """Per-step traced-memory peak above the pre-step level and bytes retained (tracemalloc)."""
    ctrl = _controller(inputs[0])
    peak, kept = np.empty(len(inputs)), np.empty(len(inputs))
    tracemalloc.start()
    for k, inp in enumerate(inputs):
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        ctrl.step(inp)
        now, top = tracemalloc.get_traced_memory()
        peak[k], kept[k] = top - before, now - before
    tracemalloc.stop()
    return {
        "peak_bytes_p50": float(np.median(peak)),
        "peak_bytes_max": float(peak.max()),
        "kept_bytes_mean": float(kept[len(kept) // 2 :].mean()),
    }


def _loop_plumbing(inputs: list) -> dict[str, dict[str, float]]:
    """Thread CPU time (us) per tick of the controller service's own work around the step, on a
    real node (:class:`services.controller.service._ControllerNode`, a Zenoh peer with no remote
    subscriber, so a put costs only its local part): ``decode`` the period message (the subscriber
    thread's work), ``publish`` both TorqueCommands, ``book`` the tick (record, telemetry: a
    ControllerState every third tick, the timing batches)."""
    import zenoh

    from services.controller import service as svc
    from shared.messages import JointState

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    ctrl = _controller(inputs[0])
    outs = []
    for inp in inputs[:2000]:
        out = ctrl.step(inp)
        outs.append((out, out.tau.copy()))
    payloads = [
        JointState(seq=k, t_sim_s=inp.t_s, k=k, q=inp.q, qd=inp.qd).encode() for k, inp in enumerate(inputs[:2000])
    ]
    cpu = time.thread_time_ns
    figures = {name: np.empty(len(outs)) for name in ("decode", "publish", "book")}
    with zenoh.open(conf) as session:
        node: Any = svc._ControllerNode(session, svc.ControllerServiceConfig())
        new_api = hasattr(node, "end_tick")  # a revision of before the authority shell and the tick log: the old calls
        gc.collect()
        gc.freeze()
        for k, ((out, tau), payload) in enumerate(zip(outs, payloads)):
            c0 = cpu()
            js = JointState.decode(payload)
            c1 = cpu()
            if new_api:
                node.authority.publish(k, js.t_sim_s, tau, 1)
            else:
                node.publish_torques(k, js.t_sim_s, tau, 1)
            c2 = cpu()
            if new_api:
                node.end_tick(k, js.t_sim_s, out, (1.0, 2.0, 3.0, 4.0, False), "real time")
            else:
                node.timing.record(k, 1.0, 2.0, 3.0, 4.0, False)
                node.count_tick(k, js.t_sim_s, out)
            node.telemetry(k, js.t_sim_s, out)
            c3 = cpu()
            figures["decode"][k], figures["publish"][k], figures["book"][k] = (
                (c1 - c0) * 1e-3,
                (c2 - c1) * 1e-3,
                (c3 - c2) * 1e-3,
            )
        gc.unfreeze()
        node.undeclare()
    total = figures["decode"] + figures["publish"] + figures["book"]
    return {
        name: {"p50": float(np.median(v)), "mean": float(v.mean())} for name, v in [*figures.items(), ("total", total)]
    }


def _stats(dt_us: np.ndarray) -> dict[str, float]:
    p50, p90, p99 = np.percentile(dt_us, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "n": int(dt_us.size)}


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """Hot passes, one paced pass and the allocation pass of the controller under ``args.code_root``."""
    inputs = _inputs(args.inputs)
    hot = [_pass(inputs, 0.0) for _ in range(args.hot_repeats)]
    paced_us, paced_cpu_us, _ = _pass(inputs[: args.paced_steps], args.pace_ms * 1e-3)
    if args.tau_out:
        np.save(args.tau_out, hot[0][2])
    return {
        "code_root": str(args.code_root),
        "hot": _stats(np.concatenate([h[0] for h in hot])),
        "hot_cpu": _stats(np.concatenate([h[1] for h in hot])),
        "hot_pass_medians": [float(np.median(h[1])) for h in hot],
        "paced": _stats(paced_us),
        "paced_cpu": _stats(paced_cpu_us),
        "alloc": _allocations(inputs),
        "loop": _loop_plumbing(inputs),
    }


def _export(ref: str, into: Path) -> None:
    """``git archive`` of revision ``ref`` of this checkout into directory ``into``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)


def _child(code_root: Path, args: argparse.Namespace, tau_out: Path) -> dict[str, Any]:
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--code-root",
        str(code_root),
        "--inputs",
        str(args.inputs),
        "--hot-repeats",
        str(args.hot_repeats),
        "--paced-steps",
        str(args.paced_steps),
        "--pace-ms",
        str(args.pace_ms),
        "--tau-out",
        str(tau_out),
        "--child",
    ]
    env = dict(os.environ, PYTHONPATH=str(code_root))
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout)


def _over_rounds(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """Median over the rounds of every figure, and the range of the p50s."""
    out: dict[str, Any] = {"rounds": rounds}
    for part in ("hot", "hot_cpu", "paced", "paced_cpu", "alloc"):
        out[part] = {key: float(np.median([r[part][key] for r in rounds])) for key in rounds[0][part]}
    out["loop"] = {
        name: {key: float(np.median([r["loop"][name][key] for r in rounds])) for key in ("p50", "mean")}
        for name in rounds[0]["loop"]
    }
    for part in ("hot", "hot_cpu", "paced", "paced_cpu"):
        out[part]["p50_range"] = [min(r[part]["p50"] for r in rounds), max(r[part]["p50"] for r in rounds)]
    return out


def _row(name: str, r: dict[str, Any]) -> str:
    a = r["alloc"]
    parts = []
    for part in ("hot_cpu", "paced_cpu", "hot", "paced"):
        p = r[part]
        parts.append(
            f"{part:9s} p50/p90/p99 {p['p50']:6.1f} {p['p90']:6.1f} {p['p99']:7.1f} us "
            f"(p50 {p['p50_range'][0]:.0f}-{p['p50_range'][1]:.0f})"
        )
    loop = ", ".join(f"{k} {v['mean']:.1f}" for k, v in r["loop"].items())
    return (
        f"{name:5s} "
        + "\n      ".join(parts)
        + f"\n      alloc peak p50 {a['peak_bytes_p50']:5.0f} B, kept {a['kept_bytes_mean']:4.1f} B/step"
        f"\n      service plumbing per tick, CPU us (mean): {loop}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--inputs",
        type=Path,
        default=Path(tempfile.gettempdir()) / "bench_controller_inputs.npz",
        help="recorded inputs (recorded by a default in-process run when the file is absent)",
    )
    ap.add_argument("--against", metavar="REF", help="also measure the controller of git revision REF")
    ap.add_argument("--rounds", type=int, default=2, help="runs of each version (alternating with --against)")
    ap.add_argument("--hot-repeats", type=int, default=3, help="hot passes per run")
    ap.add_argument("--paced-steps", type=int, default=4000, help="ticks of the paced pass (from the start)")
    ap.add_argument("--pace-ms", type=float, default=2.5)
    ap.add_argument("--code-root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    ap.add_argument("--tau-out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", metavar="FILE", help="write the results as JSON (- for stdout)")
    args = ap.parse_args()
    _import_root(args.code_root)
    if not args.inputs.exists():
        record_inputs(args.inputs)
    if args.child:  # a subprocess measuring one version: JSON on stdout
        print(json.dumps(measure(args)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        results: dict[str, Any] = {"uptime": os.getloadavg()}
        roots = {"new": ROOT}
        if args.against:
            roots = {"old": Path(tmp) / "old", "new": ROOT}
            roots["old"].mkdir()
            _export(args.against, roots["old"])
        runs: dict[str, list] = {name: [] for name in roots}
        for _ in range(args.rounds):
            for name, root in roots.items():
                runs[name].append(_child(root, args, Path(tmp) / f"tau_{name}.npy"))
        for name in roots:
            results[name] = _over_rounds(runs[name])
        if args.against:
            tau_old, tau_new = np.load(Path(tmp) / "tau_old.npy"), np.load(Path(tmp) / "tau_new.npy")
            results["max_abs_tau_diff_Nm"] = float(np.abs(tau_new - tau_old).max())
            results["ratio_new_over_old"] = {
                m: results["new"][m]["p50"] / results["old"][m]["p50"] for m in ("hot_cpu", "paced_cpu", "hot", "paced")
            }
            # rounds alternate old and new: the ratio within each round is the least loaded by the
            # changing load of a shared host
            results["round_ratios"] = {
                m: [n[m]["p50"] / o[m]["p50"] for o, n in zip(runs["old"], runs["new"])]
                for m in ("hot_cpu", "paced_cpu")
            }
            results["max_rel_tau_diff"] = float(np.abs(tau_new - tau_old).max() / np.abs(tau_old).max())
    print(
        f"load average at the start {results['uptime']}; per run {results['new']['hot']['n']:.0f} hot steps, "
        f"{results['new']['paced']['n']:.0f} paced steps ({args.pace_ms} ms sleep); {args.rounds} rounds"
    )
    for name in ("old", "new"):
        if name in results:
            print(_row(name, results[name]))
    if args.against:
        r = results["ratio_new_over_old"]
        print(
            f"new/old p50: CPU time hot {r['hot_cpu']:.2f} (old/new {1 / r['hot_cpu']:.1f}x), paced "
            f"{r['paced_cpu']:.2f} (old/new {1 / r['paced_cpu']:.1f}x); wall time hot {r['hot']:.2f}, paced "
            f"{r['paced']:.2f}; max |tau_new - tau_old| {results['max_abs_tau_diff_Nm']:.2e} N m "
            f"({results['max_rel_tau_diff']:.1e} of max |tau_old|)"
        )
        rr = results["round_ratios"]
        print(
            "new/old per round (CPU p50): hot "
            + " ".join(f"{x:.2f}" for x in rr["hot_cpu"])
            + f" (median {np.median(rr['hot_cpu']):.2f}); paced "
            + " ".join(f"{x:.2f}" for x in rr["paced_cpu"])
            + f" (median {np.median(rr['paced_cpu']):.2f})"
        )
    write_json(results, args.json)


if __name__ == "__main__":
    main()
