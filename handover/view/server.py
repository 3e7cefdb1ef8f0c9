"""The viewer's servers on this machine: Rerun's gRPC server (the data) and its web build (the page).

The web viewer ships inside the ``rerun-sdk`` wheel and is served from here, so the page works with no
internet access (it asks for one web font, which fails quietly). The data stays in the gRPC server's
buffer (:data:`SERVER_MEMORY_LIMIT`), so a browser opened late still gets the run from its start.
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import quote

import rerun as rr

from handover.view.draw import blueprint
from handover.view.launch import DEFAULT_WEB_PORT

DEFAULT_GRPC_PORT = 9876
SERVER_MEMORY_LIMIT = "512MiB"
"""What the gRPC server keeps for late viewers; past it the oldest data goes first."""
APPLICATION_ID = "handover"


@dataclass(frozen=True)
class Served:
    """A running viewer: the stream to log to, the gRPC URI and the page's URL."""

    rec: rr.RecordingStream
    grpc_uri: str
    url: str


def page_url(web_port: int, grpc_uri: str, host: str = "127.0.0.1") -> str:
    """The web viewer's page, told where its data is (``?url=rerun+http://.../proxy``)."""
    return f"http://{host}:{web_port}/?url={quote(grpc_uri, safe='')}"


def serve(
    web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT, recording_id: str | None = None
) -> Served:
    """Start the gRPC server and the web viewer (no browser is opened), send the layout; the servers
    live as long as this process."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    grpc_uri = rr.serve_grpc(
        grpc_port=grpc_port, default_blueprint=blueprint(), recording=rec, server_memory_limit=SERVER_MEMORY_LIMIT
    )
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_uri)
    return Served(rec=rec, grpc_uri=grpc_uri, url=page_url(web_port, grpc_uri))
