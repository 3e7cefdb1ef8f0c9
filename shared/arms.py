"""The rig's arms, one identity: :class:`Arm`.

An arm's value is its row in every per-arm array ((n, 6) joint readings, (n, 3) hand forces, the
``rho`` shares), in the order of the paper's hand forces ``f1, f2``; its :attr:`Arm.key` (``"arm1"``)
names it in the wiring table's keys, in the messages' ``arm`` field on the wire and in the MuJoCo
model's name prefixes (``arm1/j1``); its :attr:`Arm.number` (1, 2, ...) is the paper's, as in the
model's ``handle1`` and ``grasp1``.

The paper's rig has two (:data:`ARMS`, the default of every run); the relay (``--arms N --scenario
relay``, the paper's future work) has up to :data:`MAX_ARMS` (:func:`arms_of`), in-process and on the
live rig. The wire may name any of them (:data:`ARM_KEYS`); which are wired is the run's ``arms``.
"""

from __future__ import annotations

from enum import IntEnum

from shared.errors import ConfigError


class Arm(IntEnum):
    """One arm of the rig; ``int(arm)`` is its row index (0: arm 1, 1: arm 2, ...)."""

    ARM1 = 0
    ARM2 = 1
    ARM3 = 2
    ARM4 = 3

    def __str__(self) -> str:
        """Its key, so that logs and messages name it as the wire does (``int(arm)`` is its row)."""
        return self.key

    @property
    def number(self) -> int:
        """The paper's arm number: 1, 2, ..."""
        return self.value + 1

    @property
    def key(self) -> str:
        """The arm's name in keys, messages and model prefixes: ``"arm1"``, ``"arm2"``."""
        return f"arm{self.number}"

    @classmethod
    def from_key(cls, key: str) -> Arm:
        """The arm named ``key`` (``"arm1"`` -> :attr:`ARM1`); ConfigError naming the arms otherwise."""
        try:
            return _BY_KEY[key]
        except (KeyError, TypeError):
            raise ConfigError(f"no arm {key!r}; the arms: {', '.join(ARM_KEYS)}") from None


MAX_ARMS = len(Arm)
"""The most arms a rig has (the relay's)."""

ARMS: tuple[Arm, ...] = (Arm.ARM1, Arm.ARM2)
"""The paper's two arms, in row order: the live rig's, and the default of every run."""

ARM_KEYS: tuple[str, ...] = tuple(a.key for a in Arm)
"""Every arm's name (``"arm1"`` to ``"arm4"``), in row order: what a key's arm chunk and a message's
``arm`` field may say. A rig of ``n`` arms listens to the first ``n`` only (:func:`arms_of`)."""

_BY_KEY: dict[str, Arm] = {a.key: a for a in Arm}


def arms_of(n: int) -> tuple[Arm, ...]:
    """The first ``n`` arms (2 to :data:`MAX_ARMS`), in row order; ConfigError otherwise."""
    if not (isinstance(n, int) and 2 <= n <= MAX_ARMS):
        raise ConfigError(f"a rig has 2 to {MAX_ARMS} arms, got {n!r}")
    return tuple(Arm)[:n]
