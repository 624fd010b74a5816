#!/usr/bin/env python3
"""Write the edge-emu Zenoh router config (JSON5): TLS listener, mutual TLS, access control.

    python deploy/make-router-config.py [--devices 4] [--system default] [--listen tls/0.0.0.0:7447]
        [--certs /etc/edge-emu/tls] [-o deploy/zenoh/router.json5]

``deploy/zenoh/router.json5`` is this script's output for the defaults (a test checks that they
agree).  Regenerate it for another number of devices, or for your system id(s).

Access control (zenoh 1.x ``access_control``), enforced by the router: every client connects to
the router (client mode), so every message crosses it.  ``default_permission: "deny"``; each role
is a *subject* matched by the common name of its client certificate (``deploy/gen-certs.sh``
issues ``<role>.edge-emu``), and is allowed only its part of the key space of
``edge_emulator/transport/keys.py``:

=========  ==================================================  ========================================
role       may publish (router ingress put)                    may subscribe to (and receive)
=========  ==================================================  ========================================
device-k   device/k/features, device/k/offer                   rollout/*/device/k, rollout/commit
server     server/predictions, server/snr                      device/*/features, rollout/*/server,
                                                               rollout/commit
adapter    rollout/*/device/*, rollout/*/server,               device/*/offer, server/snr,
           rollout/commit, adapter/status                      adapter/status
monitor    (nothing)                                           everything under edge/<sys>/
=========  ==================================================  ========================================

plus liveliness: each role declares tokens only under ``alive/<its role>/`` (a device only
``alive/device/k``); server, adapter and monitor may watch every token.  A message is delivered
only when the router allows both its ingress from the publisher and its egress to the
subscriber, so e.g. a device cannot read another device's weights, nor publish predictions or a
rollout.  Every publishing role is also told which subscriptions exist (declarations only,
no data: a declared zenoh publisher sends only while it knows of a matching subscriber).
Keys are relative to ``edge/<system>``: the rules are generated per system id (``--system``,
default ``default``; several: ``--system lab1,lab2``). A wildcard is refused: with ``'*'`` the
identities of one deployment could use the keys of every other system on the router.

Stdlib only: it runs on a router host without the package installed.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = "edge"
CN_SUFFIX = ".edge-emu"
DEFAULT_CERTS = "/etc/edge-emu/tls"
DEFAULT_LISTEN = "tls/0.0.0.0:7447"
MAX_MESSAGE_BYTES = 64 << 20

PUB = ["put", "delete"]


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def role_rules(role: str, p: str, k: int | None = None) -> list[dict]:
    """Allow rules of one role; ``p`` is the key prefix ``edge/<system>``."""
    alive_all = f"{p}/alive/**"
    query: list[str] = []  # what it may ask the adapter's rollout queryable for
    serve: list[str] = []  # what it may answer queries on
    watch = [alive_all]  # liveliness tokens it may follow
    if role == "device":
        pub = [f"{p}/device/{k}/features", f"{p}/device/{k}/offer", f"{p}/status/device/{k}"]
        sub = [f"{p}/rollout/*/device/{k}", f"{p}/rollout/commit", f"{p}/adapter/status"]
        query = [f"{p}/rollout/*/device/{k}", f"{p}/rollout/commit"]
        token = [f"{p}/alive/device/{k}"]
    elif role == "server":
        pub = [f"{p}/server/predictions", f"{p}/server/snr", f"{p}/status/server/*"]
        # status/device/*: the devices' frame clock (when the server is not given --fps/--t0)
        sub = [f"{p}/device/*/features", f"{p}/rollout/*/server", f"{p}/rollout/commit", f"{p}/status/device/*"]
        query = [f"{p}/rollout/*/server", f"{p}/rollout/commit"]
        token = [f"{p}/alive/server/*"]
    elif role == "adapter":
        pub = [f"{p}/rollout/*/device/*", f"{p}/rollout/*/server", f"{p}/rollout/commit", f"{p}/adapter/status",
               f"{p}/status/adapter/*"]
        sub = [f"{p}/device/*/offer", f"{p}/server/snr", f"{p}/status/*/*"]
        serve = [f"{p}/rollout/**"]
        token = [f"{p}/alive/adapter/*"]
    elif role == "monitor":
        pub = []
        sub = [f"{p}/**"]
        token = [f"{p}/alive/cli/*"]
    else:
        raise ValueError(f"unknown role {role!r}")
    name = f"device-{k}" if role == "device" else role
    rules = []
    if pub:
        rules.append(_rule(f"{name}:publish", "ingress", PUB, pub))
        # and learn which subscriptions exist: a declared publisher sends only while a matching
        # subscriber is known (zenoh's write-side filtering), and the subscribers' declarations
        # are wildcards (status/*/*, device/*/features, **) that a rule must *include*, so the
        # declarations themselves (metadata, never data) may reach every publishing role
        interest = [f"{p}/**"]
        rules.append(_rule(f"{name}:interest", "egress", ["declare_subscriber"], interest))
    rules.append(_rule(f"{name}:subscribe", "ingress", ["declare_subscriber"], sub))
    rules.append(_rule(f"{name}:receive", "egress", PUB, sub))
    if query:
        rules.append(_rule(f"{name}:query", "ingress", ["query"], query))
        rules.append(_rule(f"{name}:query-reply", "egress", ["reply"], query))
    if serve:
        rules.append(_rule(f"{name}:serve", "ingress", ["declare_queryable", "reply"], serve))
        rules.append(_rule(f"{name}:serve-query", "egress", ["query"], serve))
    rules.append(_rule(f"{name}:token", "ingress", ["liveliness_token"], token))
    rules.append(_rule(f"{name}:watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], watch))
    rules.append(_rule(f"{name}:watch-receive", "egress", ["liveliness_token"], watch))
    return rules


SYSTEM_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")  # a system id is one key chunk (edge_emulator.transport.keys)


def system_ids(system: str) -> list[str]:
    ids = [x.strip() for x in str(system).split(",") if x.strip()]
    if not ids:
        raise ValueError("--system needs at least one system id")
    for x in ids:
        if not SYSTEM_RE.match(x):
            raise ValueError(f"bad system id {x!r}: the rules are per system id (letters, digits, '_', '-', '.'); "
                             "a wildcard would open every system on this router to these identities")
    return ids


def _rules_for(role: str, systems: list[str], k: int | None) -> list[dict]:
    """The role's rules with the key expressions of every system id."""
    merged: list[dict] = []
    for i, sysid in enumerate(systems):
        for j, r in enumerate(role_rules(role, f"{ROOT}/{sysid}", k)):
            if i == 0:
                merged.append(r)
            else:
                merged[j]["key_exprs"] += r["key_exprs"]
    return merged


def build(devices: int = 4, system: str = "default", listen: str = DEFAULT_LISTEN, certs: str = DEFAULT_CERTS) -> dict:
    if devices < 0:
        raise ValueError("--devices must be >= 0")
    systems = system_ids(system)
    rules, subjects, policies = [], [], []
    identities = [("device", k) for k in range(devices)] + [("server", None), ("adapter", None), ("monitor", None)]
    for role, k in identities:
        name = f"device-{k}" if role == "device" else role
        rs = _rules_for(role, systems, k)
        rules += rs
        subjects.append({"id": name, "cert_common_names": [name + CN_SUFFIX]})
        policies.append({"id": name, "subjects": [name], "rules": [r["id"] for r in rs]})
    conf: dict = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": 0},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{certs}/ca.pem",
                    "listen_certificate": f"{certs}/router.pem",
                    "listen_private_key": f"{certs}/router.key",
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
                # the largest message accepted from a link (zenoh's default: 1 GiB); a weight
                # bundle is a few MiB, every other message a few KiB (the processes cap each kind)
                "rx": {"max_message_size": MAX_MESSAGE_BYTES},
            }
        },
    }
    return conf


HEADER = """\
// edge-emu Zenoh router: TLS listener, mutual TLS (client certificates from deploy/gen-certs.sh),
// multicast scouting and gossip off, access control: every role may use only its own keys.
// GENERATED by deploy/make-router-config.py ({args}); edit that script, not this file.
// Use: edge-emu router --zenoh-config /etc/edge-emu/zenoh/router.json5
// Subjects are matched by certificate common name (<role>.edge-emu): the access control is only
// as strong as the mTLS that authenticates them, so keep enable_mtls true and protocols ["tls"].
"""


def _dump(v, indent: int = 0) -> str:
    """JSON, one line per rule / subject / policy (short enough to read and diff)."""
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(v, dict) and (indent < 3 or any(isinstance(x, dict) for x in v.values())):
        items = [f"{inner}{json.dumps(k)}: {_dump(x, indent + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(v, list) and any(isinstance(x, dict) for x in v):
        items = [f"{inner}{json.dumps(x, separators=(', ', ': '))}" for x in v]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return json.dumps(v, separators=(", ", ": "))


def render(conf: dict, args: str) -> str:
    return HEADER.format(args=args) + _dump(conf) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, default=4, help="device identities device-0..N-1 (default 4)")
    ap.add_argument("--system", default="default",
                    help="system id(s) the rules cover, comma separated (default 'default'; no wildcards)")
    ap.add_argument("--listen", default=DEFAULT_LISTEN, help=f"router endpoint (default {DEFAULT_LISTEN})")
    ap.add_argument("--certs", default=DEFAULT_CERTS, help=f"directory of ca.pem/router.pem/router.key (default {DEFAULT_CERTS})")
    ap.add_argument("-o", "--output", type=Path, help="write here (default: stdout)")
    a = ap.parse_args(argv)
    try:
        conf = build(a.devices, a.system, a.listen, a.certs)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    shown = f"--devices {a.devices} --system '{a.system}' --listen {a.listen} --certs {a.certs}"
    text = render(conf, shown)
    if a.output:
        a.output.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
