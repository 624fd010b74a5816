"""Scenario files: a timeline of what happens to a running system (``edge-emu up --scenario``).

A scenario is a TOML file (or the name of a shipped one, ``edge_emulator/scenarios/<name>.toml``)::

    name = "drift"
    description = "..."

    [run]                      # what `up` runs (an option given on the command line wins)
    devices = 4
    source = "photo"           # labeled source domain (when `up` trains the source model)
    target = "art_painting"    # the stream's domain at t = 0
    duration = 420             # seconds of streaming (the timeline's end)
    link_snr = "5"             # every link's SNR at t = 0 (as --link-snr)
    window = 10                # seconds per accuracy window in the report

    [builtin]                  # the same scenario on the built-in data (render / clutter / webcam)
    source = "render"
    domains = { art_painting = "clutter", cartoon = "webcam" }

    [[events]]                 # times in seconds from the start of streaming
    at = 120
    kind = "snr"               # link 2 fades from 5 to -15 dB over 10 s (ramp 0: a step)
    link = 2
    from = 5                   # optional: the link's SNR just before
    to = -15
    ramp = 10

    [[events]]
    at = 210
    kind = "domain"            # the stream switches to another domain's scenes
    domain = "cartoon"

    [[events]]
    at = 330
    kind = "device_down"       # device 3's process is killed (SIGKILL: as power loss looks)
    device = 3

    [[events]]
    at = 360
    kind = "device_up"         # and started again (it reloads, refetches the rollout, rejoins)
    device = 3

Links and devices are numbered from 1, as in ``--snr-schedule`` (link 1 is device index 0).

The schema is checked with msgspec (unknown fields refused); every error is one line naming the
file and the field (``drift.toml: events[2].link: 5 is outside 1..4``), raised as
:class:`ScenarioError` (a ``ConfigError``: the CLI exits 2).

On the built-in data (whose domains are exactly ``clutter``, ``render``, ``webcam``) every domain
the scenario names is translated through its ``[builtin]`` table (:meth:`Scenario.for_domains`);
on any other dataset the names are used as they are and must exist there.

What the devices apply at run time (:class:`LinkPlan`): the SNR events compiled into one
linear-in-dB :class:`~edge_emulator.channels.schedule.SnrSchedule` over the scenario's clock
(a step is a 1 ms ramp) and the domain timeline; ``up`` publishes both once streaming starts,
signed (:func:`sign_plan`), and each device evaluates them per frame at the frame's capture time.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Union

import msgspec

from ..config import ConfigError, parse_snr

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

#: a step is this long a linear ramp (SnrSchedule's times increase strictly)
STEP_S = 1e-3
BUILTIN_DOMAIN_SET = frozenset({"clutter", "render", "webcam"})


class ScenarioError(ConfigError):
    """A scenario file that cannot be run (one line, naming the file and the field)."""


class Run(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    target: str
    duration: float
    devices: int = 4
    source: str | None = None
    link_snr: str | float | list[float] | None = None
    fps: float | None = None
    window: float = 10.0


class Builtin(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    source: str | None = None
    domains: dict[str, str] = {}


class Event(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, tag_field="kind"):
    at: float


class DomainEvent(Event, tag="domain"):
    domain: str


class SnrEvent(Event, tag="snr"):
    link: int
    to: float
    from_: float | None = msgspec.field(default=None, name="from")
    ramp: float = 0.0


class DeviceDown(Event, tag="device_down"):
    device: int


class DeviceUp(Event, tag="device_up"):
    device: int


AnyEvent = Union[DomainEvent, SnrEvent, DeviceDown, DeviceUp]


class ScenarioFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    run: Run
    name: str = ""
    description: str = ""
    builtin: Builtin | None = None
    events: list[AnyEvent] = []


def event_text(e: Event) -> str:
    """One event in a few words (the report and the plot)."""
    if isinstance(e, SnrEvent):
        frm = "" if e.from_ is None else f"{e.from_:g} -> "
        return f"link {e.link} {frm or 'to '}{e.to:g} dB" + (f" over {e.ramp:g} s" if e.ramp > 0 else "")
    if isinstance(e, DomainEvent):
        return f"stream -> {e.domain}"
    if isinstance(e, DeviceDown):
        return f"device {e.device} down"
    return f"device {e.device} up"


def event_kind(e: Event) -> str:
    return type(e).__struct_config__.tag


@dataclass(frozen=True)
class Scenario:
    """A checked scenario: its file's content and where it came from."""

    spec: ScenarioFile
    path: Path

    @property
    def name(self) -> str:
        return self.spec.name or self.path.stem

    @property
    def run(self) -> Run:
        return self.spec.run

    @property
    def events(self) -> list[AnyEvent]:
        return sorted(self.spec.events, key=lambda e: e.at)

    def domains(self) -> list[str]:
        """Every domain the stream shows, in order of appearance (the target first)."""
        out = [self.run.target]
        for e in self.events:
            if isinstance(e, DomainEvent) and e.domain not in out:
                out.append(e.domain)
        return out

    def for_domains(self, available: list[str] | tuple[str, ...]) -> "Scenario":
        """This scenario on a dataset with these domains: on the built-in data the names go
        through the ``[builtin]`` table; elsewhere they must exist as they are."""
        avail = set(available)
        names = self.domains() + ([self.run.source] if self.run.source else [])
        if avail == BUILTIN_DOMAIN_SET and not set(names) <= avail:
            b = self.spec.builtin
            if b is None:
                raise self.error("builtin", "this scenario names domains the built-in data lacks "
                                 f"({', '.join(sorted(set(names) - avail))}) and has no [builtin] table")
            missing = sorted(d for d in self.domains() if d not in avail and d not in b.domains)
            if missing:
                raise self.error("builtin.domains", f"no built-in domain for {', '.join(missing)}")
            tr = lambda d: d if d in avail else b.domains.get(d)  # noqa: E731
            src = b.source or (tr(self.run.source) if self.run.source else None)
            run = msgspec.structs.replace(self.run, target=tr(self.run.target), source=src)
            events = [msgspec.structs.replace(e, domain=tr(e.domain)) if isinstance(e, DomainEvent) else e
                      for e in self.spec.events]
            out = Scenario(msgspec.structs.replace(self.spec, run=run, events=events), self.path)
        else:
            out = self
        for what, d in [("run.target", out.run.target)] + [
                (f"events[{i}].domain", e.domain) for i, e in enumerate(out.spec.events) if isinstance(e, DomainEvent)] + (
                [("run.source", out.run.source)] if out.run.source else []):
            if d not in avail:
                raise out.error(what, f"unknown domain {d!r}; the data has {', '.join(sorted(avail))}")
        return out

    def error(self, field: str, msg: str) -> ScenarioError:
        return ScenarioError(f"scenario {self.path.name}: {field}: {msg}")

    def link_plan(self, base_db: list[float]) -> "LinkPlan":
        return LinkPlan.of(self, base_db)


# --------------------------------------------------------------------------- loading
def shipped() -> dict[str, Path]:
    """The scenarios shipped with the package: name -> file."""
    root = resources.files("edge_emulator") / "scenarios"
    out = {}
    if root.is_dir():
        for f in root.iterdir():
            if f.name.endswith(".toml"):
                out[f.name[:-5]] = Path(str(f))
    return dict(sorted(out.items()))


def resolve(name_or_path: str | Path) -> Path:
    """A file path as given, or the name of a shipped scenario (``drift``)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or "/" in str(name_or_path):
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {p}")
        return p
    found = shipped()
    if str(name_or_path) not in found:
        raise ScenarioError(f"unknown scenario {str(name_or_path)!r}: give a .toml file or one of "
                            f"{', '.join(found) or '(none shipped)'}")
    return found[str(name_or_path)]


def _where(path: str) -> str:
    """msgspec's ``$.events[0].at`` -> ``events[0].at``."""
    return path[2:] if path.startswith("$.") else path.lstrip("$") or "(top level)"


def load(name_or_path: str | Path) -> Scenario:
    """Read, schema-check and sanity-check a scenario (ScenarioError, one line, on any fault)."""
    path = resolve(name_or_path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"scenario {path.name}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario {path.name}: not valid TOML: {exc}") from None
    try:
        spec = msgspec.convert(doc, ScenarioFile)
    except msgspec.ValidationError as exc:
        msg, _, where = str(exc).partition(" - at `")
        if where:
            raise ScenarioError(f"scenario {path.name}: {_where(where.rstrip('`'))}: {msg}") from None
        raise ScenarioError(f"scenario {path.name}: {msg}") from None
    s = Scenario(spec, path)
    check(s)
    return s


def check(s: Scenario) -> None:
    """What the schema cannot say: ranges, order, overlaps (first fault, one line)."""
    r = s.run
    if r.devices < 1:
        raise s.error("run.devices", f"must be >= 1, got {r.devices}")
    if not r.duration > 0:
        raise s.error("run.duration", f"must be > 0, got {r.duration:g}")
    if r.fps is not None and not r.fps > 0:
        raise s.error("run.fps", f"must be > 0, got {r.fps:g}")
    if not r.window > 0:
        raise s.error("run.window", f"must be > 0, got {r.window:g}")
    if r.link_snr is not None:
        try:
            parse_snr(r.link_snr, r.devices)
        except ConfigError as exc:
            raise s.error("run.link_snr", str(exc)) from None
    link_busy: dict[int, float] = {}
    down: set[int] = set()
    order = sorted(range(len(s.spec.events)), key=lambda i: s.spec.events[i].at)
    for i in order:
        e, f = s.spec.events[i], f"events[{i}]"
        if not 0 <= e.at <= r.duration:
            raise s.error(f"{f}.at", f"{e.at:g} s is outside the run (0..{r.duration:g} s)")
        if isinstance(e, SnrEvent):
            if not 1 <= e.link <= r.devices:
                raise s.error(f"{f}.link", f"{e.link} is outside 1..{r.devices}")
            if e.ramp < 0:
                raise s.error(f"{f}.ramp", f"must be >= 0 s, got {e.ramp:g}")
            for name, v in (("to", e.to), ("from", e.from_)):
                if v is not None and not -60 <= v <= 60:
                    raise s.error(f"{f}.{name}", f"{v:g} dB is outside -60..60 dB")
            if e.at < link_busy.get(e.link, -1.0) + STEP_S * 2:
                raise s.error(f"{f}.at", f"link {e.link} changes again before its previous change ended "
                              f"({link_busy[e.link]:g} s)")
            link_busy[e.link] = e.at + e.ramp
        elif isinstance(e, (DeviceDown, DeviceUp)):
            if not 1 <= e.device <= r.devices:
                raise s.error(f"{f}.device", f"{e.device} is outside 1..{r.devices}")
            if isinstance(e, DeviceDown):
                if e.device in down:
                    raise s.error(f"{f}.device", f"device {e.device} is down already")
                down.add(e.device)
                if len(down) == r.devices:
                    raise s.error(f"{f}.device", "every device would be down (keep at least one up)")
            else:
                if e.device not in down:
                    raise s.error(f"{f}.device", f"device {e.device} is not down")
                down.discard(e.device)


# --------------------------------------------------------------------------- what devices apply
@dataclass(frozen=True)
class LinkPlan:
    """The SNR schedule (linear in dB, a step = a 1 ms ramp) and the domain timeline on the
    scenario's clock (seconds from the start of streaming): what every device evaluates per frame."""

    schedule: str  # SnrSchedule text ('' when no link changes)
    base_db: tuple[float, ...]
    domain_times: tuple[float, ...]  # increasing; domain_names[i] from domain_times[i] on
    domain_names: tuple[str, ...]

    @classmethod
    def of(cls, s: Scenario, base_db: list[float]) -> "LinkPlan":
        pts: dict[int, list[tuple[float, float]]] = {}
        cur = {k: float(b) for k, b in enumerate(base_db)}
        for e in s.events:
            if not isinstance(e, SnrEvent):
                continue
            k = e.link - 1
            p = pts.setdefault(k, [])
            start = e.from_ if e.from_ is not None else cur[k]
            if e.ramp > 0:
                p += [(max(0.0, e.at - STEP_S), cur[k]), (e.at, start), (e.at + e.ramp, e.to)] if e.from_ is not None \
                    else [(e.at, start), (e.at + e.ramp, e.to)]
            else:
                p += [(max(0.0, e.at - STEP_S), cur[k]), (e.at, e.to)]
            cur[k] = e.to
        text = ";".join(f"{k + 1}:" + ",".join(f"{t:.6g}s={v:.6g}" for t, v in _strict(p)) for k, p in sorted(pts.items()))
        times, names = [0.0], [s.run.target]
        for e in s.events:
            if isinstance(e, DomainEvent):
                times.append(float(e.at))
                names.append(e.domain)
        return cls(text, tuple(float(b) for b in base_db), tuple(times), tuple(names))

    def snr_schedule(self):
        from ..channels.schedule import SnrSchedule

        if not self.schedule:
            return None
        return SnrSchedule.parse(self.schedule, list(self.base_db), interp="linear")

    def snr_at(self, t: float) -> list[float]:
        sch = self.snr_schedule()
        return list(self.base_db) if sch is None else [float(v) for v in sch.at(t)]

    def domain_at(self, t: float) -> str:
        name = self.domain_names[0]
        for ti, n in zip(self.domain_times, self.domain_names):
            if t >= ti:
                name = n
        return name

    def to_message(self, origin: float) -> dict:
        return {"origin": float(origin), "schedule": self.schedule, "base_db": list(self.base_db),
                "domain_times": list(self.domain_times), "domain_names": list(self.domain_names)}

    @classmethod
    def from_message(cls, m: dict) -> tuple["LinkPlan", float]:
        return cls(str(m["schedule"]), tuple(float(b) for b in m["base_db"]), tuple(float(t) for t in m["domain_times"]),
                   tuple(str(n) for n in m["domain_names"])), float(m["origin"])


def _strict(p: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Drop a point whose time does not exceed the previous one's (a ramp starting at t = 0)."""
    out: list[tuple[float, float]] = []
    for t, v in p:
        if out and t <= out[-1][0]:
            out[-1] = (out[-1][0], v) if t == out[-1][0] else out[-1]
            continue
        out.append((t, v))
    return out


def plan_signature(key: bytes, fields: dict, system: str) -> bytes:
    """HMAC-SHA256 of a link plan message's canonical JSON and the system id, with the
    deployment's signing key: only ``up`` (holding the key) can change a device's link."""
    doc = json.dumps({**{k: fields[k] for k in ("origin", "schedule", "base_db", "domain_times", "domain_names")},
                      "system": system}, sort_keys=True, separators=(",", ":")).encode()
    return hmac.new(key, b"edge-emulator/link-plan/v1\x00" + doc, hashlib.sha256).digest()


def check_plan(msg: dict, key: bytes, system: str) -> None:
    from ..transport import WireError

    sig = msg.get("sig")
    if not isinstance(sig, (bytes, bytearray)):
        raise WireError("no_signature", "link plan is not signed")
    if not hmac.compare_digest(plan_signature(key, msg, system), bytes(sig)):
        raise WireError("bad_signature", "link plan HMAC mismatch: wrong key, system or tampered plan")
    if len(msg["domain_times"]) != len(msg["domain_names"]) or not msg["domain_times"]:
        raise WireError("bad_plan", "domain timeline lengths differ")
