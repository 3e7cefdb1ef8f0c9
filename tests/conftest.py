"""The suite's tiers and the fixtures its modules share.

Every test carries exactly one tier marker (registered in pyproject.toml); collection fails for a test
with none or with two:

- ``unit``: pure, no process started, no Zenoh session, no whole rig and no MuJoCo rendering;
- ``inprocess``: the whole rig in this one process (a ``handover simulate`` run, MuJoCo rendering of the
  rig), no child process, no Zenoh session;
- ``live``: starts processes, or opens network ports (Zenoh sessions, the link relays).

A module of one tier says so once (``pytestmark = pytest.mark.unit``), a module that mixes them marks each
test. ``make test-fast`` runs ``-m 'unit or inprocess'`` on two pytest-xdist workers. A test is held to its
tier while it runs (set-up, call, teardown): a ``unit`` or ``inprocess`` test that starts a Python child
(``subprocess`` of this interpreter or of ``handover``, ``multiprocessing``) or opens a Zenoh session fails
saying so, and so does a ``unit`` test that builds the in-process rig or a MuJoCo renderer. The terminal
summary ends with each tier's test count and summed wall time (setup, call and teardown; under xdist the
controller sums the workers' reports). The session fixtures ``default_run``, ``moving_run`` and ``swap_run``
are in-process runs that several modules read (once per worker). Functions that tests import are in
tests/builders.py; docs/testing.md has the how-to.
"""

from __future__ import annotations

import contextlib
import multiprocessing.process
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from handover.sim import SimResult
    from services.plant.plant import Plant

os.environ.setdefault("MUJOCO_GL", "egl")  # before any test module imports mujoco: headless rendering, as make test
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy and scipy load: as every handover command (cli.py)

TIERS = ("unit", "inprocess", "live")
"""The tier markers, fastest first (the order of the summary's lines)."""


def _tiers_of(item: pytest.Item) -> list[str]:
    return sorted({m.name for m in item.iter_markers() if m.name in TIERS}, key=TIERS.index)


class TierBreach(Exception):
    """A test did what its tier rules out (see the module docstring)."""


def _is_python_child(args: Any) -> bool:
    """Whether a ``subprocess.Popen`` argument list starts this interpreter, a Python or ``handover``."""
    argv = [args] if isinstance(args, (str, bytes, os.PathLike)) else list(args or [])
    if not argv:
        return False
    first = os.fsdecode(argv[0])
    return first == sys.executable or Path(first.split()[0]).name.startswith(("python", "handover"))


@contextlib.contextmanager
def _held_to(tier: str) -> Iterator[list[str]]:
    """Within: what ``tier`` rules out raises :class:`TierBreach` where it is done; yields the list of what was
    done (for the caller to fail a phase whose code caught the exception, or did it on another thread)."""
    breaches: list[str] = []
    if tier == "live":
        yield breaches
        return
    import mujoco
    import zenoh

    def refuse(what: str) -> Callable[..., Any]:
        def refused(*args: Any, **kwargs: Any) -> Any:
            breaches.append(what)
            raise TierBreach(f"a test marked {tier} {what} (the tiers: docs/testing.md)")

        return refused

    real_popen_init = subprocess.Popen.__init__

    def popen_init(self: subprocess.Popen, args: Any, *more: Any, **kwargs: Any) -> None:
        if _is_python_child(args):
            refuse(f"started a Python child, {args!r:.100}")()
        real_popen_init(self, args, *more, **kwargs)

    patches: list[tuple[Any, str, Any]] = [
        (subprocess.Popen, "__init__", popen_init),
        (multiprocessing.process.BaseProcess, "start", refuse("started a multiprocessing child")),
        (zenoh, "open", refuse("opened a Zenoh session")),
    ]
    if tier == "unit":
        from handover import sim

        patches += [
            (mujoco.Renderer, "__init__", refuse("made a MuJoCo renderer")),
            (sim.InProcessRig, "__init__", refuse("built the in-process rig")),
        ]
    saved = [(owner, name, owner.__dict__[name]) for owner, name, _ in patches]
    try:
        for owner, name, replacement in patches:
            setattr(owner, name, replacement)
        yield breaches
    finally:
        for owner, name, original in saved:
            setattr(owner, name, original)


class _Tiers:
    """The collection's check (exactly one tier per test), each test held to its tier while it runs, and for
    the terminal summary each tier's tests with the sum of their phases' durations (s)."""

    def __init__(self) -> None:
        self.tier_of: dict[str, str] = {}
        self.times: dict[str, dict[str, float]] = {tier: {} for tier in TIERS}

    @pytest.hookimpl(tryfirst=True)  # before -m deselects: an untiered test fails every run, not only make test
    def pytest_collection_modifyitems(self, items: list[pytest.Item]) -> None:
        wrong = [(item.nodeid, _tiers_of(item)) for item in items if len(_tiers_of(item)) != 1]
        if wrong:
            lines = "\n".join(f"  {nodeid}: {', '.join(tiers) or 'no tier'}" for nodeid, tiers in wrong)
            raise pytest.UsageError(
                f"{len(wrong)} test(s) without exactly one tier marker of {', '.join(TIERS)} "
                f"(docs/testing.md says which is which):\n{lines}"
            )
        self.tier_of = {item.nodeid: _tiers_of(item)[0] for item in items}

    def _held(self, item: pytest.Item) -> Iterator[None]:
        tier = self.tier_of.get(item.nodeid)
        if tier is None:  # pytester's inner runs and the like
            return (yield)
        with _held_to(tier) as breaches:
            result = yield
        if breaches:  # the code caught the TierBreach, or did it on another thread
            raise TierBreach(f"a test marked {tier} {breaches[0]} (the tiers: docs/testing.md)")
        return result

    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_setup(self, item: pytest.Item) -> Iterator[None]:
        return (yield from self._held(item))

    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_call(self, item: pytest.Item) -> Iterator[None]:
        return (yield from self._held(item))

    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_teardown(self, item: pytest.Item) -> Iterator[None]:
        return (yield from self._held(item))

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        tier = self.tier_of.get(report.nodeid)
        if not self.tier_of:  # pytest-xdist's controller: its workers collect; a report carries its markers
            tier = next((t for t in TIERS if t in report.keywords), None)
        if tier is not None:
            by_test = self.times[tier]
            by_test[report.nodeid] = by_test.get(report.nodeid, 0.0) + report.duration

    def pytest_terminal_summary(self, terminalreporter: pytest.TerminalReporter, config: pytest.Config) -> None:
        lines = [
            f"tier {tier}: {len(by_test)} tests, {sum(by_test.values()):.1f} s"
            for tier, by_test in self.times.items()
            if by_test
        ]
        for line in lines:
            terminalreporter.write_line(line)
        path = config.getoption("tiers_file")
        if path and not hasattr(config, "workerinput"):  # the controller's (or the one process's) lines
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text("".join(f"{line}\n" for line in lines))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Under pytest-xdist's ``--dist loadgroup`` (make test-fast) a module's tests run on one worker, so its
    module fixtures are made once: a test without an ``xdist_group`` mark is put in its module's group (two
    modules that read one session run name a group of their own, e.g. ``default_run``)."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--tiers-file",
        dest="tiers_file",
        default=None,
        metavar="PATH",
        help="also write the summary's tier lines to PATH (make test prints them after the live tier's)",
    )


def pytest_configure(config: pytest.Config) -> None:
    config.pluginmanager.register(_Tiers(), "tiers")


def _shared_run(**settings: Any) -> Iterator[SimResult]:
    """One ``handover.sim.run`` of ``RunConfig(**settings)`` for the whole session, its arrays read-only; its
    teardown fails the session if a test changed the summary (a shared result is read, never written)."""
    import copy

    from handover import sim
    from shared.config import RunConfig

    result = sim.run(sim.SimConfig(RunConfig(**settings)))
    for a in result.arrays.values():
        a.flags.writeable = False
    before = copy.deepcopy(result.summary)
    yield result
    assert result.summary == before, f"a test changed the shared summary of RunConfig(**{settings})"


@pytest.fixture(scope="session")
def default_run() -> Iterator[SimResult]:
    """The default run in process (``handover simulate``: stopped, dbf, the paper's design, seed 0)."""
    yield from _shared_run()


@pytest.fixture(scope="session")
def moving_run() -> Iterator[SimResult]:
    """The moving scenario in process (the base at 3 cm/s, paper Fig. 5), dbf."""
    yield from _shared_run(scenario="moving")


@pytest.fixture(scope="session")
def swap_run() -> Iterator[SimResult]:
    """The planned swap in process (``handover simulate --standby --standby-design redesign --swap-at-s 6``)."""
    yield from _shared_run(standby=True, standby_design="redesign", swap_at_s=6.0)


@pytest.fixture()
def plant() -> Plant:
    """A fresh plant of the default configuration (the nominal rig, arm 1 gripping, arm 2 retracted)."""
    from services.plant.plant import Plant, PlantConfig

    return Plant(PlantConfig())
