"""The emulator's Zenoh key-expression space.

Every key lives under ``edge/<system>`` (``<system>`` = system id, default ``"default"``), so
several emulated systems can share one router.

==========================================  =========  ==============  =====================================
key expression                              publisher  envelope kind   meaning
==========================================  =========  ==============  =====================================
``edge/<sys>/device/<k>/features``          device k   features        channel output z_k, one per frame
``edge/<sys>/device/<k>/offer``             device k   offer           un-compressed backbone features f_k
``edge/<sys>/server/predictions``           server     prediction      one decision per frame
``edge/<sys>/server/snr``                   server     snr             link SNR estimates (dB, per device)
``edge/<sys>/rollout/<version>/device/<k>`` adapter    weights         signed bundle for device k
``edge/<sys>/rollout/<version>/server``     adapter    weights         signed bundle for the server
``edge/<sys>/rollout/commit``               adapter    commit          "switch to <version> at frame N"
``edge/<sys>/alive/<role>/<id>``            anyone     (token)         liveliness token of a process
``edge/<sys>/adapter/status``               adapter    adapter_status  adaptation progress / state
``edge/<sys>/status/<role>/<id>``            that party status          its state, versions, counters (acks)
``edge/<sys>/emulator/plan``                ``up``     link_plan       a scenario's signed SNR / domain timeline
==========================================  =========  ==============  =====================================

``<k>`` is the device index (0..K-1), ``<version>`` a non-negative integer, ``<role>`` one of
:data:`ROLES`, ``<id>`` a chunk without ``/ * $ ? #``.  Subscriptions use the ``*_all``
wildcard helpers (``edge/<sys>/device/*/features`` ...).  :func:`parse_key` turns a received
key back into a :class:`ParsedKey`; :func:`role_id` into ``(role, id)``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "DEFAULT_SYSTEM",
    "SettingError",
    "ROLES",
    "KeySpace",
    "ParsedKey",
    "adapter_status",
    "alive",
    "alive_all",
    "check_chunk",
    "device_index",
    "features",
    "features_all",
    "offer",
    "offers_all",
    "parse_key",
    "predictions",
    "prefix",
    "role_id",
    "rollout_commit",
    "rollout_device",
    "rollout_device_all",
    "rollout_server",
    "rollout_server_all",
    "snr",
]

ROOT = "edge"
DEFAULT_SYSTEM = "default"
ROLES = ("device", "server", "adapter", "router", "cli")

class SettingError(ValueError):
    """A bad setting from the user (an endpoint, a system id, the signing key or its file, a zenoh
    config): the CLI reports it as one line, exit 2, never as an internal error."""


_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(value: object, what: str) -> str:
    """``value`` as a single key chunk (no ``/``, wildcards or zenoh-reserved characters)."""
    s = str(value)
    if not _CHUNK_RE.match(s):
        raise SettingError(f"bad {what} {value!r} for a key: use letters, digits, '_', '-', '.'")
    return s


def _role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"role must be one of {'/'.join(ROLES)}, got {role!r}")
    return role


def _index(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{what} must be a non-negative int, got {value!r}")
    return value


@dataclass(frozen=True)
class ParsedKey:
    """A received key, taken apart.  ``topic`` is one of ``features offer predictions snr
    rollout commit alive adapter_status``; ``role`` / ``id`` name the party the key is about
    (the publisher, or for rollouts the receiver of the bundle)."""

    system: str
    topic: str
    role: str
    id: str | None = None
    version: int | None = None

    @property
    def device(self) -> int | None:
        return int(self.id) if self.role == "device" and self.id is not None and self.id.isdigit() else None


@dataclass(frozen=True)
class KeySpace:
    """All keys of one emulated system.  ``KeySpace("lab1").features(3)``."""

    system: str = DEFAULT_SYSTEM

    def __post_init__(self) -> None:
        check_chunk(self.system, "system id")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.system}"

    # device -> server / adapter
    def features(self, k: int) -> str:
        return f"{self.prefix}/device/{_index(k, 'device index')}/features"

    def features_all(self) -> str:
        return f"{self.prefix}/device/*/features"

    def offer(self, k: int) -> str:
        return f"{self.prefix}/device/{_index(k, 'device index')}/offer"

    def offers_all(self) -> str:
        return f"{self.prefix}/device/*/offer"

    # server
    def predictions(self) -> str:
        return f"{self.prefix}/server/predictions"

    def snr(self) -> str:
        return f"{self.prefix}/server/snr"

    # adapter -> device / server
    def rollout_device(self, version: int, k: int) -> str:
        return f"{self.prefix}/rollout/{_index(version, 'version')}/device/{_index(k, 'device index')}"

    def rollout_device_all(self, k: int) -> str:
        """What device k subscribes to: its bundle of any version."""
        return f"{self.prefix}/rollout/*/device/{_index(k, 'device index')}"

    def rollout_server(self, version: int) -> str:
        return f"{self.prefix}/rollout/{_index(version, 'version')}/server"

    def rollout_server_all(self) -> str:
        return f"{self.prefix}/rollout/*/server"

    def rollout_commit(self) -> str:
        return f"{self.prefix}/rollout/commit"

    def adapter_status(self) -> str:
        return f"{self.prefix}/adapter/status"

    def rollout_all(self) -> str:
        """Everything under ``rollout/`` (the adapter's queryable: bundles and the latest commit)."""
        return f"{self.prefix}/rollout/**"

    # emulator -> devices: a scenario's link plan (edge-emu up --scenario; queryable for late joiners)
    def link_plan(self) -> str:
        return f"{self.prefix}/emulator/plan"

    # status messages: every process on its own key (who may publish there is the ACL's business)
    def status(self, role: str, id: object) -> str:
        return f"{self.prefix}/status/{_role(role)}/{check_chunk(id, 'process id')}"

    def status_all(self, role: str | None = None) -> str:
        if role is None:
            return f"{self.prefix}/status/*/*"
        return f"{self.prefix}/status/{_role(role)}/*"

    def status_party(self, key: object) -> tuple[str, str]:
        """``(role, id)`` of a status key ``edge/<sys>/status/<role>/<id>``: who may publish on it
        (the router's ACL), hence who sent it. ``WireError("bad_key")`` for any other key."""
        from .envelope import WireError

        parts = str(key).split("/")
        if len(parts) != 5 or "/".join(parts[:3]) != f"{self.prefix}/status" or parts[3] not in ROLES:
            raise WireError("bad_key", f"not a status key: {str(key)!r:.120}")
        if not _CHUNK_RE.match(parts[4]):
            raise WireError("bad_key", f"bad process id {parts[4]!r:.40} in a status key")
        return parts[3], parts[4]

    # liveliness
    def alive(self, role: str, id: object) -> str:
        return f"{self.prefix}/alive/{_role(role)}/{check_chunk(id, 'process id')}"

    def alive_all(self, role: str | None = None) -> str:
        if role is None:
            return f"{self.prefix}/alive/*/*"
        return f"{self.prefix}/alive/{_role(role)}/*"

    def everything(self) -> str:
        return f"{self.prefix}/**"


def parse_key(key: object) -> ParsedKey:
    """Take a concrete key of the table above apart; ``ValueError`` (one line) otherwise."""
    s = str(key)
    parts = s.split("/")
    bad = ValueError(f"not an edge-emulator key: {s!r}")
    if len(parts) < 3 or parts[0] != ROOT or not _CHUNK_RE.match(parts[1]):
        raise bad
    system, rest = parts[1], parts[2:]
    match rest:
        case ["device", k, ("features" | "offer") as topic] if k.isdigit():
            return ParsedKey(system, topic, "device", str(int(k)))
        case ["server", "predictions"]:
            return ParsedKey(system, "predictions", "server")
        case ["server", "snr"]:
            return ParsedKey(system, "snr", "server")
        case ["rollout", "commit"]:
            return ParsedKey(system, "commit", "adapter")
        case ["rollout", v, "device", k] if v.isdigit() and k.isdigit():
            return ParsedKey(system, "rollout", "device", str(int(k)), int(v))
        case ["rollout", v, "server"] if v.isdigit():
            return ParsedKey(system, "rollout", "server", None, int(v))
        case ["adapter", "status"]:
            return ParsedKey(system, "adapter_status", "adapter")
        case ["alive", role, pid] if role in ROLES and _CHUNK_RE.match(pid):
            return ParsedKey(system, "alive", role, pid)
    raise bad


def role_id(key: object) -> tuple[str, str | None]:
    """``(role, id)`` of a received key: ``edge/s/alive/device/3`` -> ``("device", "3")``,
    ``edge/s/device/2/features`` -> ``("device", "2")``, ``edge/s/server/snr`` ->
    ``("server", None)``."""
    p = parse_key(key)
    return p.role, p.id


def device_index(key: object) -> int:
    """Device index k of a per-device key (features, offer, device rollout, device token)."""
    p = parse_key(key)
    if p.device is None:
        raise ValueError(f"key {str(key)!r} is not about a device")
    return p.device


# module-level shortcuts, ``system`` keyword defaulting to "default"
def prefix(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).prefix


def features(k: int, system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).features(k)


def features_all(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).features_all()


def offer(k: int, system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).offer(k)


def offers_all(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).offers_all()


def predictions(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).predictions()


def snr(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).snr()


def rollout_device(version: int, k: int, system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).rollout_device(version, k)


def rollout_device_all(k: int, system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).rollout_device_all(k)


def rollout_server(version: int, system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).rollout_server(version)


def rollout_server_all(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).rollout_server_all()


def rollout_commit(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).rollout_commit()


def adapter_status(system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).adapter_status()


def alive(role: str, id: object, system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).alive(role, id)


def alive_all(role: str | None = None, system: str = DEFAULT_SYSTEM) -> str:
    return KeySpace(system).alive_all(role)
