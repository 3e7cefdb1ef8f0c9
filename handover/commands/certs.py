"""``handover certs DIR``: the CA and one key + certificate per identity for ``handover router``.

See :func:`shared.security.make_certs` for what is made and the file modes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from shared import security


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, metavar="DIR", help="directory to write ca.pem and <identity>.pem/.key to")
    p.add_argument("--force", action="store_true", help="replace certificates and keys already in DIR")


def run(args: argparse.Namespace) -> int:
    paths = security.make_certs(args.dir, force=args.force)
    print(f"wrote the CA and {', '.join(security.IDENTITIES)} certificates and keys to {paths.dir}")
    return 0
