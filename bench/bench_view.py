"""The view never disturbs the rig: the hand-over with ``handover up --view`` and a browser attached,
against the same hand-over without, side by side.

Each repeat runs both, alternating (A B A B ...): A is ``handover up --json``; B is ``handover up --view
PORT --view-hold S --json`` with headless Chromium (:mod:`handover.view.browser`) opening the page as soon
as the URL is printed, so the browser streams and renders (software WebGL) through the whole run. Printed
per figure: the run without, with, and the ratio with / without (safe-state episodes, deadline misses,
lateness and compute per tick, tip age, the plant's slipped steps and watchdog, the camera's rate, the
rig's CPU), the view's own counts (drawn, decimated, dropped), the CPU of the view and of the browser,
and a host-speed figure (:func:`bench_speed.host_speed`). ``--screenshots DIR``: the page of the last B
run, reloaded after the run (``view_live.png``: the whole run, as a late visitor sees it), and a hand-over
recorded by ``handover record`` replayed into the view (``view_replay.png``), for the README.

    python bench/bench_view.py [--repeats 2] [--screenshots docs] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_speed import host_speed  # noqa: E402

from handover.view.browser import Page, find_chromium  # noqa: E402
from handover.view.launch import free_port  # noqa: E402

CLI = [sys.executable, "-m", "handover.cli"]
ENV = {**os.environ, "MUJOCO_GL": "egl"}
RUN_TIMEOUT_S = 600.0
"""The longest one run may take before the bench gives up on it (a bound, not a figure)."""
RULER_X0, RULER_X1, RULER_Y = 232, 1575, 894
"""Where the time ruler of the view's layout is on a 1600 x 1000 page (px)."""
FIGURES: tuple[tuple[str, str], ...] = (
    ("safe_state_events", "safe-state episodes"),
    ("deadline_misses", "deadline misses"),
    ("skipped_periods", "skipped periods"),
    ("lateness_us.p50", "lateness p50 (us)"),
    ("lateness_us.p99", "lateness p99 (us)"),
    ("lateness_us.max", "lateness max (us)"),
    ("compute_us.p50", "compute p50 (us)"),
    ("compute_us.p99", "compute p99 (us)"),
    ("tip_age_ms.p99", "tip age p99 (ms)"),
    ("plant_slipped_steps", "plant slipped steps"),
    ("plant_watchdog_events", "plant watchdog events"),
    ("camera_fps", "camera fps"),
    ("cpu_cores.total", "rig CPU (cores)"),
    ("max_internal_force_N", "max internal force (N)"),
)


def _get(d: dict, path: str) -> Any:
    for part in path.split("."):
        d = d.get(part) if isinstance(d, dict) else None
    return d


def _cpu_s(pid: int) -> float | None:
    """utime + stime of process ``pid`` and its reaped children (s); None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return sum(int(v) for v in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def _tree_cpu_s(pid: int) -> float:
    """CPU (s) of process ``pid`` and every live descendant (Chromium's renderer and GPU processes)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(stat.parent.name))
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += _cpu_s(p) or 0.0
        todo.extend(children.get(p, []))
    return total


def _lines(stream, q: queue.Queue) -> None:
    for line in stream:
        q.put(line)
    q.put(None)


def run_without(work: Path) -> dict:
    """One hand-over, no view: its summary."""
    out = subprocess.run(
        [*CLI, "up", "--json", "--quiet", "--out", str(work)],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_with(work: Path, chromium: str, screenshot: Path | None) -> dict:
    """One hand-over with ``--view`` and Chromium on the page from the start: its summary, the view's
    counts, the CPU of the view and of the browser (s)."""
    proc = subprocess.Popen(
        [
            *CLI,
            "up",
            "--view",
            str(free_port()),
            "--view-hold",
            str(RUN_TIMEOUT_S),
            "--json",
            "--quiet",
            "--out",
            str(work),
        ],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    q: queue.Queue = queue.Queue()
    threading.Thread(target=_lines, args=(proc.stderr, q), daemon=True).start()
    t_end = time.monotonic() + RUN_TIMEOUT_S
    try:
        url = _wait_line(q, "view at ", t_end)
        with Page(chromium, free_port()) as page:
            page.call("Page.navigate", url=url + "&renderer=webgl")
            browser_cpu0 = _tree_cpu_s(page.proc.pid)
            while not _has_line(q, "the view stays up"):
                if time.monotonic() > t_end:
                    raise RuntimeError("the run did not end")
                page.pump(1.0)
            stats = json.loads((work / "view_stats.json").read_text())
            view_cpu = _cpu_s(stats["pid"])
            browser_cpu = _tree_cpu_s(page.proc.pid) - browser_cpu0
            page_bytes = page.bytes_from("ReadMessages")
            if screenshot is not None:  # reloaded after the run: the whole run at once, as a late visitor sees it
                page.call("Page.navigate", url=url + "&renderer=webgl")
                _shoot(page, screenshot, settle_s=60.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=120)
    summary = json.loads(stdout.strip().splitlines()[-1])
    return {
        "summary": summary,
        "view": stats,
        "view_cpu_s": view_cpu,
        "browser_cpu_s": browser_cpu,
        "page_bytes": page_bytes,
    }


_SEEN: list[str] = []


def _has_line(q: queue.Queue, text: str) -> bool:
    while True:
        try:
            line = q.get_nowait()
        except queue.Empty:
            return any(text in ln for ln in _SEEN)
        if line is None:
            return True
        _SEEN.append(line)


def _wait_line(q: queue.Queue, prefix: str, t_end: float) -> str:
    _SEEN.clear()
    while time.monotonic() < t_end:
        line = q.get(timeout=max(0.1, t_end - time.monotonic()))
        if line is None:
            break
        _SEEN.append(line)
        if prefix in line:
            return line.split(prefix, 1)[1].strip()
    raise RuntimeError(f"no {prefix!r} line:\n{''.join(_SEEN)}")


def _shoot(page: Page, path: Path, settle_s: float = 20.0) -> None:
    """Let the page take the data in, put the time cursor about 60 % along the run (a click on the time
    ruler: mid-switch in the default scenario), then screenshot."""
    page.pump(settle_s)
    try:
        page.click(RULER_X0 + 0.6 * (RULER_X1 - RULER_X0), RULER_Y)
    except Exception as exc:  # noqa: BLE001  a busy page: the screenshot at the time it shows
        print(f"bench_view: the click on the time ruler failed ({exc}); screenshot as is", file=sys.stderr)
    page.pump(5.0)
    page.screenshot(path)


def record_run(path: Path) -> None:
    """One hand-over recorded whole by ``handover record`` (camera as JPEG) to ``path``."""
    from shared.session import free_port_block

    rig, port_base = f"bv{os.getpid()}", str(free_port_block())
    session = ["--rig", rig, "--port-base", port_base]
    rec = subprocess.Popen(
        [*CLI, "record", str(path), "--image-format", "jpeg", *session],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        subprocess.run(
            [*CLI, "up", "--json", "--quiet", *session], cwd=ROOT, env=ENV, capture_output=True, timeout=RUN_TIMEOUT_S
        )
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.wait(120)


def replay_screenshot(chromium: str, path: Path) -> None:
    """A recorded hand-over (:func:`record_run`) replayed into the view, screenshot to ``path``."""
    with tempfile.TemporaryDirectory(prefix="bench-view-") as tmp:
        record_run(Path(tmp) / "run.mcap")
        proc = subprocess.Popen(
            [*CLI, "view", f"{tmp}/run.mcap", "--web-port", str(free_port()), "--grpc-port", str(free_port())],
            cwd=ROOT,
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            url = proc.stdout.readline().split("handover view: ", 1)[1].strip()
            with Page(chromium, free_port()) as page:
                page.call("Page.navigate", url=url + "&renderer=webgl")
                _shoot(page, path, settle_s=60.0)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=60)


def _median(values: list) -> float | None:
    vals = sorted(v for v in values if v is not None)
    if not vals:
        return None
    mid = len(vals) // 2
    return vals[mid] if len(vals) % 2 else 0.5 * (vals[mid - 1] + vals[mid])


def report(without: list[dict], with_: list[dict], host: dict) -> dict:
    rows = {}
    for path, label in FIGURES:
        a = _median([_get(s, path) for s in without])
        b = _median([_get(r["summary"], path) for r in with_])
        rows[label] = {
            "without": a,
            "with": b,
            "ratio": (b / a) if a not in (None, 0) and b is not None else None,
            "runs_without": [_get(s, path) for s in without],
            "runs_with": [_get(r["summary"], path) for r in with_],
        }
    extra = {
        "view CPU (s per run)": _median([r["view_cpu_s"] for r in with_]),
        "browser CPU (s per run)": _median([r["browser_cpu_s"] for r in with_]),
        "page bytes received": _median([r["page_bytes"] for r in with_]),
    }
    counts = with_[-1]["view"]["streams"]
    return {
        "rows": rows,
        "extra": extra,
        "view_streams": counts,
        "host": host,
        "repeats": len(without),
        "hosts_ok": {"without": [s.get("host") for s in without], "with": [r["summary"].get("host") for r in with_]},
    }


def print_report(res: dict) -> None:
    print(
        f"\n## bench_view: {res['repeats']} repeat(s) per side, ABAB (medians)  "
        f"[host: mj_step {res['host']['mj_step_us']:.1f} us]"
    )
    print(f"{'figure':28s} {'without view':>13s} {'with view+browser':>18s} {'with/without':>13s}")
    for label, r in res["rows"].items():

        def f(x):
            return f"{'-':>13s}" if x is None else f"{x:13.3f}" if isinstance(x, float) else f"{x:13d}"

        print(
            f"{label:28s} {f(r['without'])} {f(r['with']):>18s} {f(r['ratio'])}   "
            f"runs: {r['runs_without']} / {r['runs_with']}"
        )
    for label, v in res["extra"].items():
        print(f"{label:28s} {'':13s} {v if v is None else round(v, 2)!s:>18s}")
    print(
        "view streams (last run): "
        + ", ".join(
            f"{k} {v['drawn']} drawn / {v['received']} received "
            f"({v['decimated']} decimated, {v['overflowed']} overflowed)"
            for k, v in res["view_streams"].items()
        )
    )
    print(f"host verdicts: without {res['hosts_ok']['without']}, with {res['hosts_ok']['with']}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--screenshots", type=Path, default=None, metavar="DIR")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    chromium, why = find_chromium()
    if chromium is None:
        print(f"bench_view: {why}", file=sys.stderr)
        return 2
    host = host_speed()
    without, with_ = [], []
    with tempfile.TemporaryDirectory(prefix="bench-view-") as tmp:
        for i in range(args.repeats):
            without.append(run_without(Path(tmp) / f"a{i}"))
            last = i == args.repeats - 1
            shot = args.screenshots / "view_live.png" if args.screenshots is not None and last else None
            with_.append(run_with(Path(tmp) / f"b{i}", chromium, shot))
            print(
                f"repeat {i + 1}: without {without[-1].get('end')}, with {with_[-1]['summary'].get('end')}",
                file=sys.stderr,
                flush=True,
            )
    res = report(without, with_, host)
    print(json.dumps(res, indent=1) if args.json else "", end="")
    print_report(res)
    if args.screenshots is not None:
        replay_screenshot(chromium, args.screenshots / "view_replay.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
