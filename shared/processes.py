"""The rig's processes by name: the three services and the tools.

Read by the wiring table (:mod:`shared.keys`: publishers, subscribers, ``<service>/alive``), the run
configuration (:mod:`shared.config`: who reads which setting) and the access control
(:mod:`shared.security`); a module of its own because :mod:`shared.keys` imports
:mod:`shared.config`.
"""

from __future__ import annotations

SERVICES: tuple[str, ...] = ("plant", "vision", "controller")
"""The three processes of the rig; each declares ``<service>/alive`` and ``<service>/status``."""

TOOLS: tuple[str, ...] = ("harness", "recorder", "bench", "viewer")
"""Processes outside the control loop (the ``handover up`` harness, recordings, benchmarks, the
browser view ``handover view``); they may read ``eval/``."""
