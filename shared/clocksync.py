"""Clock offset and one-way delays between two hosts from round trips, never from comparing clocks.

The rig's services may run on different hosts (or time namespaces): their monotonic clocks share
neither origin nor rate, so a receiver subtracting a sender's timestamp from its own clock gets
the transport delay plus an unknown offset (+-100 s in the issue-11 experiment). Everything a
service measures alone is taken on its own clock (receive times, its own deadlines); what needs
both ends is measured the way NTP does (RFC 5905, section 8, "On-Wire Protocol"), from the four
timestamps of one round trip:

* ``t1`` request sent and ``t4`` reply received, on the local clock (here: the plant's, period
  ``k``'s readings out and ``TorqueCommand(k)`` in);
* ``t2`` request received and ``t3`` reply sent, on the remote clock (the controller's), carried
  back in the reply (``TorqueCommand.t_recv_ns`` and its header ``t_mono_ns``).

``offset = ((t2 - t1) + (t3 - t4)) / 2`` (remote minus local clock) and
``delay = (t4 - t1) - (t3 - t2)`` (the round trip without the remote's residence). The offset of
one sample is wrong by half the asymmetry of its two legs, at most ``delay / 2``; queueing only
adds delay, so the sample of least delay is the most trustworthy (NTP's clock filter, section
10). :class:`ClockOffset` keeps the least-delay sample over a sliding window (a monotonic deque:
O(1) amortised per sample, so it costs the plant's 1 ms loop nothing measurable) so the estimate
follows a slow drift between the clocks. With the offset, a one-way leg of any sample is
``t2 - t1 - offset`` (uplink) or ``t4 - t3 + offset`` (downlink), each uncertain by the same
bound.

Pure: no clock, no I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class RoundTrip:
    """One NTP sample (ns): ``offset`` remote minus local clock, ``delay`` the round trip without
    the remote's residence, ``residence`` the remote's own time between receive and send,
    ``rtt`` the round trip on the local clock."""

    offset: float
    delay: int
    residence: int
    rtt: int


def round_trip(t1: int, t2: int, t3: int, t4: int) -> RoundTrip:
    """The NTP sample of timestamps ``t1``/``t4`` (local clock) and ``t2``/``t3`` (remote clock), ns."""
    return RoundTrip(offset=((t2 - t1) + (t3 - t4)) / 2.0, delay=(t4 - t1) - (t3 - t2), residence=t3 - t2, rtt=t4 - t1)


class ClockOffset:
    """The remote clock's offset from the local one: the least-delay sample of the last ``window``.

    ``add(t1, t2, t3, t4)`` books one round trip and returns its :class:`RoundTrip` (None for
    one that is not causal: ``t4 < t1`` or ``t3 < t2``, or a delay below zero, which only a
    corrupted or forged timestamp gives). :attr:`offset_ns` is None before the first sample;
    :attr:`bound_ns`, half the chosen sample's delay, bounds its error whatever the asymmetry.
    """

    def __init__(self, window: int = 333) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1 sample, got {window}")
        self.window = window
        self.samples = 0
        """Causal round trips booked."""
        self.rejected = 0
        """Round trips refused as not causal."""
        self._best: deque[tuple[int, int, float]] = deque()  # (sample index, delay, offset), delays increasing

    def add(self, t1: int, t2: int, t3: int, t4: int) -> RoundTrip | None:
        rt = round_trip(t1, t2, t3, t4)
        if rt.rtt < 0 or rt.residence < 0 or rt.delay < 0:
            self.rejected += 1
            return None
        i = self.samples
        self.samples += 1
        best = self._best
        while best and best[-1][1] >= rt.delay:
            best.pop()
        best.append((i, rt.delay, rt.offset))
        while best[0][0] <= i - self.window:
            best.popleft()
        return rt

    @property
    def offset_ns(self) -> float | None:
        """Remote minus local clock (ns), from the least-delay sample of the window."""
        return self._best[0][2] if self._best else None

    @property
    def bound_ns(self) -> float | None:
        """Largest error of :attr:`offset_ns` (ns): half the delay of the sample it comes from."""
        return self._best[0][1] / 2.0 if self._best else None

    def uplink_ns(self, t1: int, t2: int) -> float | None:
        """One-way time local -> remote of a message sent at ``t1`` (local) and received at ``t2`` (remote)."""
        off = self.offset_ns
        return None if off is None else t2 - t1 - off

    def downlink_ns(self, t3: int, t4: int) -> float | None:
        """One-way time remote -> local of a message sent at ``t3`` (remote) and received at ``t4`` (local)."""
        off = self.offset_ns
        return None if off is None else t4 - t3 + off
