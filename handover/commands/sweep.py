"""``handover sweep``: the in-process hand-over over a grid of run settings (:mod:`handover.sweep`).

The grid: ``--model-error``, ``--model-error-scale``, ``--switching`` and ``--scenario`` as comma
lists, ``--period-ms`` (the control period, ms), ``--camera-rate-hz`` (``period``: one frame per control
period), ``--seeds N`` (seeds 0 .. N-1), and ``--grid FIELD=V1,V2,...`` for any other
:class:`~shared.config.RunConfig` field; ``--run-config FILE`` and ``--set FIELD=VALUE`` fix the
rest. Writes ``runs.jsonl`` (one line per finished run: rerun the same command to resume an
interrupted sweep), ``table.json``, ``table.md`` and ``sweep.png`` to ``--out DIR`` and prints the
markdown table. Local processes by default (``--jobs``, one per core); ``--scheduler ADDRESS`` sends
the runs to a Dask distributed cluster (``pip install 'handover[sweep]'``; every worker needs this
package installed).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from shared.config import load, parse_assignments
from shared.errors import ConfigError

_LIST_AXES = (
    ("model_error", "model-error presets, e.g. none,calibrated,rough"),
    ("model_error_scale", "scales of the preset's half-widths, e.g. 0.5,1,2"),
    ("scenario", "scenarios, e.g. stopped,moving"),
    ("switching", "switchings, e.g. dbf,hard,reliable"),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    for name, help_text in _LIST_AXES:
        p.add_argument("--" + name.replace("_", "-"), dest=f"axis_{name}", default=None, metavar="LIST", help=help_text)
    p.add_argument(
        "--period-ms", default=None, metavar="LIST", help="control periods (ms), e.g. 1,2,3,5,8 (the paper's is 3)"
    )
    p.add_argument(
        "--camera-rate-hz",
        default=None,
        metavar="LIST",
        help="camera rates (Hz); 'period' is one frame per control period, e.g. 60,period",
    )
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="seeds 0 .. N-1 (default 1)")
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="FIELD=V1,V2",
        help="any other RunConfig field as an axis (repeatable)",
    )
    p.add_argument("--run-config", metavar="FILE", default=None, help="a .toml or .json file of the fixed settings")
    p.add_argument(
        "--set", dest="run_set", action="append", default=[], metavar="FIELD=VALUE", help="a fixed setting (repeatable)"
    )
    p.add_argument("--out", type=Path, required=True, help="directory of runs.jsonl, table.json, table.md, sweep.png")
    p.add_argument("--jobs", type=int, default=None, help="local processes (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="a Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")


def axes_of(args: argparse.Namespace) -> list[tuple[str, list[str]]]:
    """The grid's axes from the command line, in the order model error, scale, scenario, switching,
    the ``--grid`` fields, seed (the last varies fastest)."""
    axes = [(n, getattr(args, f"axis_{n}").split(",")) for n, _ in _LIST_AXES if getattr(args, f"axis_{n}")]
    if args.period_ms:
        axes.append(("period_s", [_ms_to_s(v) for v in args.period_ms.split(",")]))
    if args.camera_rate_hz:
        axes.append(("camera_rate_hz", args.camera_rate_hz.split(",")))
    for name, values in parse_assignments(args.grid).items():
        axes.append((name, values.split(",")))
    if args.seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {args.seeds}")
    axes.append(("seed", [str(s) for s in range(args.seeds)]))
    return axes


def _ms_to_s(text: str) -> str:
    try:
        ms = float(text)
    except ValueError:
        raise ConfigError(f"--period-ms: {text!r} is not a number of milliseconds") from None
    if not ms > 0.0:
        raise ConfigError(f"--period-ms: a period must be > 0 ms, got {text!r}")
    return repr(ms / 1000.0)


def run(args: argparse.Namespace) -> int:
    from handover import sweep

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    base = load(args.run_config, None, parse_assignments(args.run_set))
    points = sweep.grid_points(base, axes_of(args))
    rows = sweep.execute(points, args.out, args.jobs, args.scheduler, sweep.ProgressBar(enabled=not args.quiet))
    paths = sweep.write_outputs(args.out, points, rows)
    print(paths["markdown"].read_text(), end="")
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0
