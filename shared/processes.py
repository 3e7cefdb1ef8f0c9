"""The rig's processes by name: the services, the controllers among them, the tools and the operator.

Read by the wiring table (:mod:`shared.keys`: publishers, subscribers, ``<service>/alive``), the run
configuration (:mod:`shared.config`: who reads which setting) and the access control
(:mod:`shared.security`); a module of its own because :mod:`shared.keys` imports
:mod:`shared.config`.
"""

from __future__ import annotations

CONTROLLERS: tuple[str, ...] = ("controller", "standby")
"""The controller processes (one program, ``handover controller --as NAME``): ``controller`` starts with
all authority, ``standby`` (``handover up --standby``) runs in shadow beside it on the same inputs. The
names are identities, not roles: after a swap or a failover ``standby`` commands and ``controller``
waits (the plant's :class:`~shared.messages.Authority` says who leads)."""
PRIMARY_CONTROLLER, STANDBY_CONTROLLER = CONTROLLERS
"""The two controller processes by name: the one that starts with authority, and the one beside it."""

SERVICES: tuple[str, ...] = ("plant", "vision", *CONTROLLERS)
"""Every service process; each declares ``<service>/alive`` and ``<service>/status``."""

CORE_SERVICES: tuple[str, ...] = ("plant", "vision", "controller")
"""The services every run starts; ``standby`` only with ``--standby``."""

TOOLS: tuple[str, ...] = ("harness", "recorder", "bench", "viewer")
"""Processes outside the control loop (the ``handover up`` harness, recordings, benchmarks, the
browser view ``handover view``); they may read ``eval/``."""

OPERATOR = "operator"
"""Who may ask the plant for a planned swap (``handover swap``): an identity of its own on a secured
rig, so that no tool's certificate (the viewer's, a recorder's) can move authority."""


def rig_services(standby: bool) -> tuple[str, ...]:
    """The services a run starts: :data:`CORE_SERVICES`, and ``standby`` when asked for."""
    return SERVICES if standby else CORE_SERVICES
