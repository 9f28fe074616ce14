"""The secured deployment (`--secure DIR`): mutual TLS on every link and an access-control list.

DIR is what `fidex certs DIR` makes: ca.pem, and NAME.pem / NAME.key per identity. A session
with `--secure` speaks only TLS, presents its own identity's certificate on every link (as
listener and as connector), and accepts only peers whose certificate the CA signed.

The access-control list runs on every session that listens: the hub the others connect to
(`fidex demo`'s router, or `fidex serve` when it listens). Zenoh applies it to the last hop only,
so a secured network is a star: one hub listens, every other process connects to it. The list
grants by certificate common name:

- every identity with a certificate in DIR may subscribe, query, reply, hold liveliness tokens
  and publish on any key, except
- `fidex/<robot>/command`: only the commander may put there, and
- `fidex/<robot>/sim/goal`: only the actuator may put there.

docs/protocol.md ("Secured deployment") shows the configuration this produces.
"""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

IDENTITIES = ("estimator", "actuator", "world", "commander", "observer")
COMMANDER, ACTUATOR = "commander", "actuator"
GUARDED_KEYS = {COMMANDER: "fidex/*/command", ACTUATOR: "fidex/*/sim/goal"}  # who alone may put where
DEFAULT_SECURE_LISTEN = ("tls/127.0.0.1:7447",)
_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
             "liveliness_query", "declare_liveliness_subscriber"]


class SecureConfigError(ValueError):
    """The certificate folder or the endpoints cannot make a secured session."""


def ca_paths(folder: Path) -> tuple[Path, Path]:
    return folder / "ca.pem", folder / "ca.key"


def identity_paths(folder: Path, name: str) -> tuple[Path, Path]:
    return folder / f"{name}.pem", folder / f"{name}.key"


def members(folder: Path) -> list[str]:
    """Every identity with a certificate in the folder."""
    return sorted(p.stem for p in folder.glob("*.pem") if p.name != "ca.pem")


def access_control(folder: Path) -> dict:
    """The ACL a hub enforces: members do anything on any key, but the guarded keys only their owner puts on."""
    everyone = members(folder)
    subjects = [{"id": "members", "cert_common_names": everyone}]
    rules = [{"id": "members", "permission": "allow", "flows": ["ingress", "egress"], "messages": _MESSAGES,
              "key_exprs": ["**"]}]
    policies = [{"rules": ["members"], "subjects": ["members"]}]
    for owner, key in GUARDED_KEYS.items():
        others = [name for name in everyone if name != owner]
        if not others:
            continue
        subjects.append({"id": f"not {owner}", "cert_common_names": others})
        rules.append({"id": f"only {owner} on {key}", "permission": "deny", "flows": ["ingress"],
                      "messages": ["put", "delete"], "key_exprs": [key]})
        policies.append({"rules": [f"only {owner} on {key}"], "subjects": [f"not {owner}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def apply_secure(config: zenoh.Config, folder: Path, identity: str, insert) -> None:
    """Make `config` a secured session of `identity`: TLS with mutual authentication on every
    endpoint (tcp/ or any other protocol refused), and the ACL when it listens. `insert(key, json5)`
    writes one entry (zenoh_args' checked insert)."""
    folder = Path(folder)
    ca, _ = ca_paths(folder)
    cert, key = identity_paths(folder, identity)
    for path, what in ((ca, "the CA certificate"), (cert, f"{identity}'s certificate"), (key, f"{identity}'s key")):
        if not path.is_file():
            raise SecureConfigError(f"--secure {folder}: no {what} ({path.name}); make them with `fidex certs {folder}`")
    endpoints = {name: _endpoints(config, f"{name}/endpoints") for name in ("listen", "connect")}
    plain = [e for group in endpoints.values() for e in group if not e.startswith("tls/")]
    if plain:
        raise SecureConfigError(f"--secure: every endpoint must be tls/..., not {', '.join(plain)}")
    tls = "transport/link/tls"
    for entry, value in (("root_ca_certificate", ca), ("listen_certificate", cert), ("listen_private_key", key),
                         ("connect_certificate", cert), ("connect_private_key", key)):
        insert(f"{tls}/{entry}", json.dumps(str(value.resolve())))
    insert(f"{tls}/enable_mtls", "true")
    insert(f"{tls}/verify_name_on_connect", "true")
    if endpoints["listen"]:
        insert("access_control", json.dumps(access_control(folder)))



def _endpoints(config: zenoh.Config, key: str) -> list[str]:
    """A config's endpoints, whether a list or Zenoh's per-mode map."""
    value = json.loads(config.get_json(key))
    if isinstance(value, dict):
        mode = json.loads(config.get_json("mode"))
        value = value.get(mode, [])
    return list(value or [])
