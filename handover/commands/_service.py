"""The one entry shape of ``handover plant``, ``handover vision`` and ``handover controller``."""

from __future__ import annotations

import argparse
import faulthandler
import signal
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from shared.service_io import setup_logging, stop_on_signals
from shared.session import config_from_args


def run_service(
    service: str, args: argparse.Namespace, cfg: Any, main: Callable[[zenoh.Config, Any, threading.Event], int]
) -> int:
    """Entry of ``handover plant|vision|controller``: session config from ``args``, logging, and
    ``main(conf, cfg, stop)`` with ``stop`` set by SIGTERM/SIGINT. Raises ConfigError for bad flags."""
    conf = config_from_args(args, service)
    setup_logging(service)
    # every thread's stack on SIGQUIT: the supervisor sends it to a child that ignores SIGTERM for
    # too long, so a hung shutdown leaves its where in the log before the SIGKILL
    faulthandler.register(signal.SIGQUIT, all_threads=True)
    zenoh.init_log_from_env_or("error")  # zenoh's own errors (link failures) go to the service log
    with stop_on_signals(signal.SIGTERM, signal.SIGINT) as stop:
        return main(conf, cfg, stop)
