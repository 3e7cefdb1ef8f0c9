"""``handover router``: the rig's Zenoh router, mutual TLS and the wiring table's ACL.

See :mod:`handover.hosts.router`.
"""

from __future__ import annotations

from handover.hosts.router import add_arguments, run

__all__ = ["add_arguments", "run"]
