"""`fidex certs DIR`: a certificate authority and one certificate per process, for `--secure DIR`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fidex.service.secure import IDENTITIES, ca_paths, identity_paths

EXAMPLES = """
examples:
  fidex certs fidex-certs                          CA + estimator, actuator, world, commander, observer
  fidex certs fidex-certs --host 192.168.1.10 --host arm.local   certificates valid for those hosts too
  fidex demo --secure fidex-certs                  then every link is mutually authenticated TLS

Writes ca.pem and ca.key (keep ca.key offline once the certificates are made), and NAME.pem and
NAME.key per identity; keys are readable by their owner only. Every certificate names its identity
as its common name (the access-control list in docs/protocol.md grants by it) and is valid for
127.0.0.1, localhost and each --host, as TLS checks the host a session connects to. An existing
folder's CA is reused, so certificates added later still join the same network.
"""

DEFAULT_DAYS = 365


DESCRIPTION = ("Make the certificates a secured fidex network runs on: mutual TLS between every process, "
               "and an identity per certificate that the access-control list grants commands by.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, help="folder for the certificates and keys (created if missing)")
    parser.add_argument("--names", nargs="+", default=list(IDENTITIES), metavar="NAME",
                        help=f"identities to make (default: {' '.join(IDENTITIES)})")
    parser.add_argument("--host", action="append", default=[], metavar="HOST",
                        help="an IP address or DNS name the certificates are valid for, besides 127.0.0.1 and "
                             "localhost (repeatable)")
    parser.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity (default: %(default)s)")
    parser.add_argument("--force", action="store_true", help="replace existing certificates of these names")


def run(args) -> int:
    try:
        from fidex.service.certificates import make_ca, make_identity
    except ImportError:
        print("fidex certs: needs the cryptography package (pip install 'fidex[secure]')", file=sys.stderr)
        return 1
    bad = [n for n in args.names if not n.replace("_", "").replace("-", "").isalnum()]
    if bad or args.days < 1:
        print(f"fidex certs: names must be letters, digits, '-' or '_' ({bad})" if bad
              else "fidex certs: --days must be >= 1", file=sys.stderr)
        return 2
    hosts = ["127.0.0.1", "localhost", *args.host]
    try:
        args.dir.mkdir(parents=True, exist_ok=True)
        ca_cert, ca_key = ca_paths(args.dir)
        if not ca_cert.exists():
            make_ca(ca_cert, ca_key, args.days)
            print(f"made the CA {ca_cert}", file=sys.stderr)
        made = []
        for name in args.names:
            cert, key = identity_paths(args.dir, name)
            if cert.exists() and not args.force:
                print(f"kept {cert} (--force replaces it)", file=sys.stderr)
                continue
            make_identity(ca_cert, ca_key, name, hosts, cert, key, args.days)
            made.append(name)
    except (OSError, ValueError) as err:
        print(f"fidex certs: {err}", file=sys.stderr)
        return 1
    if made:
        print(f"made {', '.join(made)} in {args.dir}, valid {args.days} days for {', '.join(hosts)}", file=sys.stderr)
    return 0
