"""``handover report timing|handover|video FILE.mcap``: reports from a recording; ``report handover``
also of a relay's record (``handover simulate --scenario relay --out DIR``: DIR or DIR/run.npz).

The settings of the run (the timing report's period among them) come from the recording's run
configuration (:mod:`handover.tools.reports`); ``--period-ms`` only for a recording without one.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from shared.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="report", metavar="REPORT", required=True)
    t = sub.add_parser("timing", help="controller timing jitter: histograms, percentiles, misses, verdict")
    t.add_argument("file", type=Path, metavar="FILE.mcap")
    t.add_argument("--out", type=Path, default=Path("report_timing"), help="output directory")
    t.add_argument(
        "--period-ms",
        type=float,
        default=None,
        metavar="MS",
        help="control period of a recording without a run configuration (an old file); a recording "
        "that carries one (every recording of simulate, up and record now) gives its own",
    )
    h = sub.add_parser(
        "handover",
        help="the paper's Figures 4/5 for the run (optionally vs. another run); a relay's --out directory "
        "(or its run.npz): every share against the base's position and the hand-overs' table",
    )
    h.add_argument("file", type=Path, metavar="FILE.mcap|RELAY_DIR")
    h.add_argument("--out", type=Path, default=Path("report_handover"), help="output directory")
    h.add_argument("--compare", type=Path, default=None, metavar="OTHER.mcap", help="second run, side by side")
    v = sub.add_parser("video", help="camera frames with the tracked tip drawn, as MP4")
    v.add_argument("file", type=Path, metavar="FILE.mcap")
    v.add_argument("--out", type=Path, default=Path("camera.mp4"), help="output MP4 file")
    v.add_argument("--fps", type=float, default=None, help="frame rate (default: the recorded one)")


def _progress(text: str) -> None:
    print(f"  {text}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from handover.tools import reports
    from handover.tools.mcap.reader import recovery_note

    if args.report == "handover" and (args.file.is_dir() or args.file.suffix == ".npz"):
        from handover.relay import relay_report

        if args.compare is not None:
            raise ConfigError("--compare takes two recordings (.mcap); a relay's record is reported alone")
        print(relay_report(args.file, args.out).read_text())
        return 0
    for f in (args.file, getattr(args, "compare", None)):
        if f is not None and (note := recovery_note(f)):
            print(note, file=sys.stderr)
    if args.report == "timing":
        th = reports.timing_thresholds(args.file, args.period_ms * 1e-3 if args.period_ms is not None else None)
        s = reports.timing_report(args.file, args.out, th, _progress)
        print((args.out / "timing.md").read_text())
        return 0 if s["verdict"] != reports.ERROR else 1
    if args.report == "handover":
        reports.handover_report(args.file, args.out, args.compare, _progress)
        print((args.out / "handover.md").read_text())
        return 0
    if args.out.suffix != ".mp4":
        raise ConfigError(f"--out {args.out}: expected an .mp4 file name")
    print(json.dumps(reports.video_report(args.file, args.out, args.fps, _progress)))
    return 0
