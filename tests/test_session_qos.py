"""A subscriber that stops for a while gets its stream back: zenoh's QoS is on in the rig's sessions.

Without QoS (what zenoh's low-latency transport needs) zenoh 1.10 never clears a link's congestion
flag once a droppable sample was dropped on it, and every later droppable sample on that link is
dropped (shared/session.py ``QOS_OFF_HAZARD``). On this rig that was a harness that stopped hearing the
plant's ground truth for the rest of a run, a test that never saw the controller reach ``done``, and a
Foxglove client with no controller state: the plant and the controller ran with low latency, so
every link of theirs had no QoS. bench/bench_stalled_subscriber.py prints both cases.

And a burst of express puts reaches the other end whole: each is a batch of its own, and a link's
queue has to hold the burst until its transmit thread runs (shared/session.py ``QUEUE_SIZE_JSON5``).
"""

from __future__ import annotations

import pytest
from bench_burst import burst_case
from bench_stalled_subscriber import stalled_subscriber

from shared.session import free_port_block


@pytest.mark.live
def test_a_subscriber_stopped_for_1500_ms_gets_the_plants_stream_back_at_once():
    """The plant's embedded-default session puts 20 kB every 2 ms (drop, express; no shared memory, so
    the link's socket fills), a tool's subscriber is stopped (SIGSTOP) for 1.5 s, then continued: from
    0.5 s to 3 s after it, it gets at least 500 samples (1,150-1,170 here, of at most 1,250 put); with
    QoS off it got 0 (bench/bench_stalled_subscriber.py)."""
    got = stalled_subscriber(free_port_block(3), qos=True, stop_s=1.5, after_s=3.0)
    assert got["before"] >= 300, got  # it was hearing the stream before the stop
    assert got["after"] >= 500, got


@pytest.mark.live
def test_four_express_puts_back_to_back_every_period_all_arrive():
    """A controller-session publisher puts 4 control-path samples (REAL_TIME, drop, express) back to back
    every 3 ms for 500 periods; a plant-session subscriber gets at least 99 % of the periods whole. With
    zenoh's 2 batches per priority and puts that never wait, 50 % of the samples arrived and 0 whole
    periods (bench/bench_burst.py, on one CPU and on two)."""
    got = burst_case(free_port_block(3), [], burst=4, periods=500, realtime=False)
    assert got["whole_periods"] >= 0.99, got
