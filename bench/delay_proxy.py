"""A TCP proxy that delays each direction by a fixed time (order kept), for one Zenoh link.

Stands in for ``tc qdisc ... netem delay`` where the kernel has no ``sch_netem`` (this VM): the
plant dials the proxy instead of the controller, so only the plant-controller link is delayed.
Python's own forwarding adds ~1.5 ms each way on the loaded 2-core VM (the plant measures the
one-way legs, so the figures say what the link really did). Nagle is off on both sides.

    .venv/bin/python bench/delay_proxy.py --listen 24450 --target 24449 --delay-ms 2
    handover controller --rig R --listen tcp/127.0.0.1:24449 --connect tcp/127.0.0.1:24448 \\
        --cfg scouting/gossip/enabled:false
    handover plant --rig R --listen tcp/127.0.0.1:24447 --connect tcp/127.0.0.1:24448 \\
        --connect tcp/127.0.0.1:24450 --cfg scouting/gossip/enabled:false
    handover vision --rig R --port-base 24447

(gossip off, so the controller does not learn the plant's own endpoint and bypass the proxy.)
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import time

CHUNK = 1 << 16


def _nodelay(writer: asyncio.StreamWriter) -> None:
    writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float) -> None:
    """Forward ``reader`` to ``writer``, each chunk ``delay_s`` after it was read."""
    q: asyncio.Queue = asyncio.Queue()

    async def send() -> None:
        while True:
            due, data = await q.get()
            if not data:
                writer.close()
                return
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()

    sender = asyncio.create_task(send())
    while True:
        data = await reader.read(CHUNK)
        await q.put((time.monotonic() + delay_s, data))
        if not data:
            break
    await sender


async def _serve(listen: int, target: int, delay_s: float) -> None:
    async def handle(r_in: asyncio.StreamReader, w_in: asyncio.StreamWriter) -> None:
        r_out, w_out = await asyncio.open_connection("127.0.0.1", target)
        _nodelay(w_in)
        _nodelay(w_out)
        await asyncio.gather(_pump(r_in, w_out, delay_s), _pump(r_out, w_in, delay_s), return_exceptions=True)

    server = await asyncio.start_server(handle, "127.0.0.1", listen)
    async with server:
        await server.serve_forever()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", type=int, required=True, help="loopback port the proxy listens on")
    p.add_argument("--target", type=int, required=True, help="loopback port it forwards to")
    p.add_argument("--delay-ms", type=float, required=True, help="added one-way delay per direction (ms)")
    args = p.parse_args()
    if not args.delay_ms >= 0.0:
        p.error(f"--delay-ms must be >= 0, got {args.delay_ms}")
    asyncio.run(_serve(args.listen, args.target, args.delay_ms * 1e-3))


if __name__ == "__main__":
    main()
