"""Zenoh's own command-line flags, shared by every fidex program that opens a session.

The flags are those of Zenoh's examples: -m/--mode, -e/--connect, -l/--listen, -c/--config,
--cfg KEY:VALUE and --no-multicast-scouting, and fidex's --secure DIR. Without a config file a
program is a peer (or what its caller chooses: `fidex demo` is a router) that listens on
tcp/127.0.0.1:7447 (or the endpoints its caller chooses) with multicast scouting off, so nothing
leaves the machine unless asked to. With --secure DIR the same defaults speak TLS (tls/...), every
link is mutually authenticated with the program's certificate from DIR, and a session that
listens enforces the access-control list (fidex.service.secure).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import zenoh

from fidex.service.secure import SecureConfigError, apply_secure

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
MODES = ("peer", "client", "router")


class ZenohConfigError(ValueError):
    """The Zenoh flags or config file do not make a valid configuration."""


class ZenohSessionError(RuntimeError):
    """A valid configuration that no session could be opened with (a port in use, no router there)."""


def add_zenoh_arguments(parser: argparse.ArgumentParser, listen: tuple[str, ...] = DEFAULT_LISTEN,
                        connect: tuple[str, ...] = (), mode: str = "peer", identity: str = "observer") -> None:
    """Add Zenoh's flags to `parser`. `listen`, `connect` and `mode` are what is used when neither
    the flags nor a config file say: a second program on the same host would pass listen=()
    and connect=DEFAULT_LISTEN, since two sessions cannot listen on one port. `identity` is the
    certificate the program presents under --secure (fidex.service.secure.IDENTITIES)."""
    group = parser.add_argument_group("zenoh", "session options (as in Zenoh's examples)")
    group.add_argument("-m", "--mode", choices=MODES, help=f"session mode (default: {mode})")
    group.add_argument("-e", "--connect", action="append", metavar="ENDPOINT", default=[],
                       help="endpoint to connect to, e.g. tcp/192.168.1.2:7447 (repeatable)"
                            + (f"; default {', '.join(connect)}" if connect else ""))
    group.add_argument("-l", "--listen", action="append", metavar="ENDPOINT", default=[],
                       help="endpoint to listen on (repeatable)" + (f"; default {', '.join(listen)}" if listen else ""))
    group.add_argument("-c", "--config", metavar="FILE", help="Zenoh JSON5 config file; the flags override it")
    group.add_argument("--cfg", action="append", metavar="KEY:VALUE", default=[],
                       help="one config entry, VALUE in JSON5, e.g. --cfg 'transport/shared_memory/enabled:true' "
                            "(repeatable)")
    group.add_argument("--no-multicast-scouting", action="store_true",
                       help="disable multicast scouting (already off unless a config file turns it on)")
    group.add_argument("--secure", metavar="DIR", type=Path,
                       help="mutual TLS on every link with the certificates `fidex certs DIR` made, and the "
                            "access-control list where this program listens; default endpoints become tls/ "
                            "(docs/protocol.md, Secured deployment)")
    group.add_argument("--identity", default=identity, metavar="NAME",
                       help=f"which certificate of DIR to present (default: {identity})")
    parser.set_defaults(zenoh_default_listen=list(listen), zenoh_default_connect=list(connect),
                        zenoh_default_mode=mode)


def default_listen(args: argparse.Namespace) -> list[str]:
    """Where the program listens when no flag says: its caller's default, tls/ under --secure."""
    return [_secured(e) if args.secure else e for e in args.zenoh_default_listen]


def _secured(endpoint: str) -> str:
    return "tls/" + endpoint.split("/", 1)[1] if endpoint.startswith("tcp/") else endpoint


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """The session configuration the parsed flags describe. Raises ZenohConfigError with one line."""
    if args.config:
        config = _attempt(lambda: zenoh.Config.from_file(args.config), f"config file {args.config}")
    else:
        config = zenoh.Config()
        _insert(config, "scouting/multicast/enabled", "false")
        if (args.mode or args.zenoh_default_mode) != "client" and not args.listen:
            _insert(config, "listen/endpoints", json.dumps(default_listen(args)))
        if not args.connect and args.zenoh_default_connect:
            connect = [_secured(e) if args.secure else e for e in args.zenoh_default_connect]
            _insert(config, "connect/endpoints", json.dumps(connect))
        if not args.mode:
            _insert(config, "mode", json.dumps(args.zenoh_default_mode))
    if args.mode:
        _insert(config, "mode", json.dumps(args.mode))
    if args.connect:
        _insert(config, "connect/endpoints", json.dumps(args.connect))
    if args.listen:
        _insert(config, "listen/endpoints", json.dumps(args.listen))
    if args.no_multicast_scouting:
        _insert(config, "scouting/multicast/enabled", "false")
    for entry in args.cfg:
        key, sep, value = entry.partition(":")
        if not sep or not key or not value:
            raise ZenohConfigError(f"--cfg {entry!r}: expected KEY:VALUE, e.g. mode:\"client\"")
        _insert(config, key, value, f"--cfg {entry}")
    if args.secure is not None:
        try:
            apply_secure(config, args.secure, args.identity, lambda key, value: _insert(config, key, value))
        except SecureConfigError as err:
            raise ZenohConfigError(str(err)) from None
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    """zenoh.open, failing with one readable line."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        raise ZenohSessionError(f"cannot open the Zenoh session: {describe_error(err)}") from None


def describe_error(err: Exception) -> str:
    """A Zenoh error as one readable line, without its Rust source locations."""
    text = " ".join(str(err).split())
    if text.startswith("Json5Err"):
        return "the value is not JSON5 (strings need quotes)"
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)
    return re.sub(r'^Str\("(.*)"\)$', r"\1", text.strip())


def _insert(config: zenoh.Config, key: str, value: str, what: str | None = None) -> None:
    _attempt(lambda: config.insert_json5(key, value), what or f"{key}={value}")


def _attempt(action, what: str):
    try:
        return action()
    except zenoh.ZError as err:
        raise ZenohConfigError(f"zenoh config: {what}: {describe_error(err)}") from None
