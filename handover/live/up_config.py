"""The configuration of one ``handover up`` run (:class:`UpConfig`), apart from :mod:`handover.live.up`
so that the topologies (:mod:`handover.live.topology`) read it without importing the run's path."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from handover.hosts import netns
from handover.hosts.link import LinkSpec
from handover.live.faults import Fault
from shared.config import DEFAULTS, RunConfig


@dataclass(frozen=True)
class UpConfig:
    """One distributed run: the run settings (handed to every service), ports, where to write the run."""

    run: RunConfig = DEFAULTS
    port_base: int | None = None
    """None: a free block of loopback ports."""
    rig: str | None = None
    """None: a unique rig name, so parallel runs never hear each other."""
    out_dir: Path | None = None
    secure: bool = False
    """Behind ``handover router``: mutual TLS and the ACL (see the module docstring)."""
    certs_dir: Path | None = None
    """``secure`` only: certificates made by ``handover certs``; None: made in the work dir."""
    faults: tuple[Fault, ...] = ()
    """Faults injected at stated sim times (:mod:`handover.live.faults`); the summary's ``faults`` says
    what was done."""
    hosts: str = "loopback"
    """``loopback``: one host; ``netns``: one network and time namespace per service (module doc)."""
    netns_subnet: str = netns.DEFAULT_SUBNET
    clock_offsets_s: dict[str, int] | None = None
    """``netns`` only: CLOCK_MONOTONIC offset per service (s); None:
    :data:`handover.hosts.netns.DEFAULT_OFFSETS_S`; all zero: no time namespaces."""
    link: LinkSpec = dataclasses.field(default_factory=LinkSpec)
    """``netns`` only: the emulated link of every inter-host path."""
    partition_at_s: float | None = None
    """``netns`` only: sim time (s) at which the partition of ``link.partition_for_s`` starts; None: none."""
