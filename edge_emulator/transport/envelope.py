"""msgpack message envelope.

Every payload on the wire is one msgpack map::

    {"v": ENVELOPE_VERSION, "kind": "<kind>", <field>: <value>, ...}

Arrays (``np.ndarray`` / ``torch.Tensor``) travel as ``{"dtype": "float32", "shape": [..],
"data": <little-endian raw bytes>}`` (:func:`encode_array`), never as msgpack lists.

:func:`decode` checks a payload against a *schema*: a dict ``field -> spec``, where a spec is
a Python type (``int``, ``float``, ``str``, ``bool``, ``bytes``, ``list``, ``dict``), an
:class:`Array`, ``ListOf(spec)``, ``DictOf(spec)`` or ``Opt(spec)``.  Array fields come out
as ``np.ndarray``.  Fields not in the schema pass through untouched (newer senders may add
fields); schemas live in :data:`SCHEMAS` and processes may extend them
(:func:`register_schema`).  Every refusal is a :class:`WireError` (a ``ValueError``) with a
one-line message and a short ``reason`` code, for counting in a :class:`RejectCounter`.

Sizes are checked before anything is copied: :func:`decode` refuses a payload longer than its
kind's cap (``too_large``: :data:`MAX_PAYLOAD_BYTES`, or the receiver's own, exact ``max_bytes``,
e.g. the edge server's ``a_out`` floats) before unpacking it, and an array's dtype, shape and
byte count are checked against its spec before its data is copied.
"""

from __future__ import annotations

import functools
import logging
import math
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "ALLOWED_DTYPES",
    "ENVELOPE_VERSION",
    "MAX_ARRAY_BYTES",
    "MAX_PAYLOAD_BYTES",
    "SCHEMAS",
    "Array",
    "DictOf",
    "ListOf",
    "Opt",
    "RejectCounter",
    "WireError",
    "decode",
    "decode_array",
    "encode",
    "encode_array",
    "is_finite",
    "register_schema",
    "safe_callback",
]

log = logging.getLogger(__name__)

ENVELOPE_VERSION = 1
ALLOWED_DTYPES = ("float16", "float32", "float64", "int8", "uint8", "int32", "int64", "bool")
MAX_ARRAY_BYTES = 1 << 30  # 1 GiB: default cap of one decoded array (no schema uses it)
#: the cap of one payload of each kind, checked before it is unpacked (receivers that know the
#: exact sizes pass a tighter ``max_bytes`` to :func:`decode`); other kinds: ``DEFAULT_MAX_PAYLOAD``
MAX_PAYLOAD_BYTES: dict[str, int] = {
    "features": 64 << 10,  # z: a_out float32 (a_out <= 2048 for every backbone)
    "offer": 64 << 10,  # f: a_in float16 / float32 (a_in <= 2048)
    "prediction": 64 << 10,  # probs: C floats
    "snr": 16 << 10,
    "commit": 64 << 10,
    "adapter_status": 16 << 10,
    "link_plan": 16 << 10,
    "status": 64 << 10,
    "weights": 64 << 20,  # one compressor or the decoder, float32 (see VersionManager for the exact cap)
}
DEFAULT_MAX_PAYLOAD = 64 << 10


class WireError(ValueError):
    """A payload was refused.  ``reason`` is a short code (``not_msgpack``, ``wrong_kind``...),
    ``str(err)`` a one-line human message."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------- arrays
def _is_tensor(a: Any) -> bool:
    torch = sys.modules.get("torch")  # a tensor exists only if torch is imported already
    return torch is not None and isinstance(a, torch.Tensor)


def _to_numpy(a: Any) -> np.ndarray:
    if isinstance(a, np.ndarray):
        return a
    if _is_tensor(a):
        t = a.detach().cpu()
        if t.dtype.is_complex or str(t.dtype).removeprefix("torch.") not in ALLOWED_DTYPES:
            raise TypeError(f"tensor dtype {t.dtype} not sendable; allowed: {', '.join(ALLOWED_DTYPES)}")
        return t.numpy()
    raise TypeError(f"expected np.ndarray or torch.Tensor, got {type(a).__name__}")


def _is_array_like(a: Any) -> bool:
    return isinstance(a, np.ndarray) or _is_tensor(a)


def encode_array(a: Any) -> dict[str, Any]:
    """``{"dtype", "shape", "data"}`` with little-endian C-order bytes."""
    arr = _to_numpy(a)
    name = arr.dtype.name
    if name not in ALLOWED_DTYPES:
        raise TypeError(f"array dtype {arr.dtype} not sendable; allowed: {', '.join(ALLOWED_DTYPES)}")
    le = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
    return {"dtype": name, "shape": [int(n) for n in arr.shape], "data": le.tobytes()}


def decode_array(d: Any, *, max_bytes: int = MAX_ARRAY_BYTES, copy: bool = True) -> np.ndarray:
    """Inverse of :func:`encode_array`, validated; ``WireError(reason="bad_array")``.

    ``copy=False`` returns a read-only view on the payload bytes (no copy of big arrays)."""

    def bad(msg: str) -> WireError:
        return WireError("bad_array", f"bad array: {msg}")

    if not isinstance(d, Mapping):
        raise bad(f"expected a map with dtype/shape/data, got {type(d).__name__}")
    missing = [k for k in ("dtype", "shape", "data") if k not in d]
    if missing:
        raise bad(f"missing {', '.join(missing)}")
    dtype, shape, data = d["dtype"], d["shape"], d["data"]
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise bad(f"dtype {dtype!r} not allowed")
    if not isinstance(shape, (list, tuple)) or len(shape) > 32:
        raise bad(f"shape must be a list of at most 32 ints, got {shape!r:.80}")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise bad(f"shape must hold non-negative ints, got {list(shape)!r:.80}")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise bad(f"data must be bytes, got {type(data).__name__}")
    dt = np.dtype(dtype).newbyteorder("<")
    count = math.prod(shape)
    nbytes = count * dt.itemsize
    if nbytes > max_bytes:
        raise bad(f"{nbytes} bytes exceeds the cap of {max_bytes}")
    if len(data) != nbytes:
        raise bad(f"{len(data)} data bytes for shape {list(shape)} {dtype} (need {nbytes})")
    arr = np.frombuffer(data, dtype=dt, count=count).reshape(shape)
    if dtype == "bool" and count and np.frombuffer(data, dtype=np.uint8).max() > 1:
        raise bad("bool data holds bytes other than 0/1")
    arr = arr.astype(arr.dtype.newbyteorder("="), copy=False)
    return arr.copy() if copy else arr


def is_finite(a: Any) -> bool:
    """True when every element is finite (no NaN / inf); non-float arrays always are."""
    arr = _to_numpy(a)
    if arr.dtype.kind not in "fc":
        return True
    return bool(np.isfinite(arr).all())


# --------------------------------------------------------------------------- schema specs
@dataclass(frozen=True)
class Array:
    """An array field.  ``dtypes``: accepted dtype names (None = any allowed);
    ``ndim``: required rank (None = any); ``shape``: per-dim sizes, None entries free."""

    dtypes: tuple[str, ...] | None = None
    ndim: int | None = None
    shape: tuple[int | None, ...] | None = None
    max_bytes: int = MAX_ARRAY_BYTES

    def check(self, name: str, value: Any) -> np.ndarray:
        # dtype and shape from the metadata first: nothing is copied for an array of the wrong size
        if isinstance(value, Mapping):
            dtype, shape = value.get("dtype"), value.get("shape")
            if self.dtypes is not None and isinstance(dtype, str) and dtype not in self.dtypes:
                raise WireError("bad_array", f"field {name!r}: dtype {dtype} not in {list(self.dtypes)}")
            if isinstance(shape, (list, tuple)):
                if self.ndim is not None and len(shape) != self.ndim:
                    raise WireError("bad_array", f"field {name!r}: rank {len(shape)}, expected {self.ndim}")
                if self.shape is not None and (len(shape) != len(self.shape) or any(
                        s is not None and s != n for s, n in zip(self.shape, shape))):
                    raise WireError("bad_array", f"field {name!r}: shape {list(shape)!r:.80}, expected {list(self.shape)}")
        try:
            arr = decode_array(value, max_bytes=self.max_bytes)
        except WireError as e:
            raise WireError("bad_array", f"field {name!r}: {e}") from None
        if self.dtypes is not None and arr.dtype.name not in self.dtypes:
            raise WireError("bad_array", f"field {name!r}: dtype {arr.dtype.name} not in {list(self.dtypes)}")
        if self.ndim is not None and arr.ndim != self.ndim:
            raise WireError("bad_array", f"field {name!r}: rank {arr.ndim}, expected {self.ndim}")
        if self.shape is not None and (
            arr.ndim != len(self.shape) or any(s is not None and s != n for s, n in zip(self.shape, arr.shape))
        ):
            raise WireError("bad_array", f"field {name!r}: shape {list(arr.shape)}, expected {list(self.shape)}")
        return arr


@dataclass(frozen=True)
class ListOf:
    item: Any


@dataclass(frozen=True)
class DictOf:
    """A map with str keys and values of ``value``."""

    value: Any


@dataclass(frozen=True)
class Opt:
    """The field may be absent (then it decodes to ``default``) or nil."""

    spec: Any
    default: Any = None


def _type_name(spec: Any) -> str:
    if isinstance(spec, type):
        return spec.__name__
    if isinstance(spec, Array):
        return "array"
    if isinstance(spec, ListOf):
        return f"list[{_type_name(spec.item)}]"
    if isinstance(spec, DictOf):
        return f"dict[str, {_type_name(spec.value)}]"
    if isinstance(spec, Opt):
        return f"{_type_name(spec.spec)} | None"
    return repr(spec)


def _check(name: str, spec: Any, value: Any) -> Any:
    def wrong() -> WireError:
        return WireError("wrong_type", f"field {name!r}: expected {_type_name(spec)}, got {type(value).__name__}")

    if isinstance(spec, Opt):
        return None if value is None else _check(name, spec.spec, value)
    if isinstance(spec, Array):
        return spec.check(name, value)
    if isinstance(spec, ListOf):
        if not isinstance(value, (list, tuple)):
            raise wrong()
        return [_check(f"{name}[{i}]", spec.item, v) for i, v in enumerate(value)]
    if isinstance(spec, DictOf):
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise wrong()
        return {k: _check(f"{name}.{k}", spec.value, v) for k, v in value.items()}
    if spec is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong()
        return float(value)
    if spec is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong()
        return value
    if spec is bytes:
        if not isinstance(value, (bytes, bytearray)):
            raise wrong()
        return bytes(value)
    if spec is list:
        if not isinstance(value, (list, tuple)):
            raise wrong()
        return list(value)
    if spec is Any or spec is object:
        return value
    if isinstance(spec, type):
        if not isinstance(value, spec):
            raise wrong()
        return value
    raise TypeError(f"bad schema spec for field {name!r}: {spec!r}")


# --------------------------------------------------------------------------- message kinds
_F32_VEC = Array(dtypes=("float32",), ndim=1, max_bytes=MAX_PAYLOAD_BYTES["features"])

SCHEMAS: dict[str, dict[str, Any]] = {
    # device k -> server: channel output of one frame.  t_* are unix seconds (time.time()).
    "features": {
        "frame": int,
        "device": int,
        "version": int,  # model version that produced z
        "t_capture": float,
        "t_send": float,
        "z": _F32_VEC,  # [a_out]
        "label": Opt(int),  # ground truth, for metrics only; never used for decisions
        # digital links: the equalised received pilot symbols, re/im interleaved (channels/pilots.py)
        "pilots": Opt(Array(dtypes=("float32",), ndim=1, max_bytes=4 * 2 * 64)),
    },
    # device k -> adapter: un-compressed backbone features for adaptation
    "offer": {
        "frame": int,
        "device": int,
        "version": int,
        "f": Array(dtypes=("float16", "float32"), ndim=1, max_bytes=MAX_PAYLOAD_BYTES["offer"]),  # [a_in]
        "t": float,
        "label": Opt(int),
    },
    # server -> anyone: one decision per frame
    "prediction": {
        "frame": int,
        "version": int,
        "pred": int,
        "probs": Array(dtypes=("float16", "float32"), ndim=1, max_bytes=MAX_PAYLOAD_BYTES["prediction"]),  # [C]
        "complete": bool,  # all K devices' features arrived in time
        "missing": ListOf(int),  # device indices that were zero-filled
        "latency_ms": float,  # decision time - earliest t_capture
        "t_decision": Opt(float),
        "label": Opt(int),
        "transport_ms": Opt(float),  # the largest device publish -> server receive of the frame's views
        "mismatched": Opt(bool),  # a view of another model version was zeroed
    },
    # server -> anyone: link SNR estimates, dB, in device order
    "snr": {
        "t": float,
        "snr_db": ListOf(float),
        "frame": Opt(int),
        # label-free health of the current version's predictions (server.health.HealthMonitor.snapshot:
        # version, window, epsilon, n / ref_n, confidence, entropy, kept (+ _sd, ref_), mmd, mmd_null(_sd))
        "health": Opt(DictOf(Opt(float))),
        "snr_views": Opt(ListOf(int)),  # views in each link's estimation window
    },
    # adapter -> devices + server: switch to `version` at frame `switch_frame`
    "commit": {
        "version": int,
        "switch_frame": int,
        "sha256": DictOf(str),  # party ("server", "device/0", ...) -> hex digest of its bundle
        "t": Opt(float),
        # signed (transport.weights.commit_signature: HMAC over the canonical JSON of the fields above
        # and, when given, the deployment's system id, base checkpoint digest and rollout id)
        "sig": Opt(bytes),
        "system": Opt(str),
        "base": Opt(str),
        "rollout": Opt(str),
    },
    # up --scenario -> devices: the SNR schedule and domain timeline on the scenario's clock
    # (emulator.scenario.LinkPlan; signed: emulator.scenario.plan_signature)
    "link_plan": {
        "origin": float,  # unix time of the scenario's t = 0
        "schedule": str,  # channels.schedule.SnrSchedule text, linear in dB ('' : no change)
        "base_db": ListOf(float),
        "domain_times": ListOf(float),
        "domain_names": ListOf(str),
        "sig": Opt(bytes),
    },
    # adapter -> anyone: progress
    "adapter_status": {
        "state": str,  # idle | collecting | training | rolling_out | committed | failed
        "version": int,
        "t": float,
        "progress": Opt(float),
        "detail": Opt(str),
        "offers": Opt(bool),  # whether the devices should offer their features (absent: while collecting)
    },
    # every process -> anyone, on status/<role>/<id>: its state (the rollout's acknowledgements)
    "status": {
        "role": str,
        "id": str,
        "t": float,
        "pid": int,
        "state": str,
        "version": int,  # active model version
        "staged": Opt(int),  # highest verified, not yet active version
        "staged_sha": Opt(str),
        "frame": Opt(int),  # last frame produced / seen
        "fps": Opt(float),
        "counters": Opt(DictOf(int), {}),
        "rejected": Opt(DictOf(int), {}),
        "switched_at": Opt(float),  # unix time this party activated `version`
        "active_sha": Opt(str),  # SHA-256 of the bundle of `version` (None for the initial version 0)
        "t0": Opt(float),  # a device's frame clock: frame n is captured at t0 + n / fps
        "info": Opt(dict, {}),
    },
    # signed weight bundle (see weights.py); signature checked there
    "weights": {
        "version": int,
        "party": str,
        "alg": Opt(str),
        "header": Opt(str),
        "sig": Opt(bytes),
        "tensors": bytes,
    },
}


def register_schema(kind: str, fields: Mapping[str, Any], *, extend: bool = True) -> dict[str, Any]:
    """Add a message kind, or (``extend=True``) add fields to an existing one."""
    if not isinstance(kind, str) or not kind:
        raise ValueError("kind must be a non-empty string")
    if not extend or kind not in SCHEMAS:
        SCHEMAS[kind] = {}
    SCHEMAS[kind].update(fields)
    return SCHEMAS[kind]


# --------------------------------------------------------------------------- encode / decode
def _encode_value(v: Any) -> Any:
    if _is_array_like(v):
        return encode_array(v)
    if isinstance(v, dict):
        return {k: _encode_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_encode_value(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def encode(kind: str, **fields: Any) -> bytes:
    """One envelope: ``{"v", "kind", **fields}`` as msgpack bytes (arrays via encode_array)."""
    if not isinstance(kind, str) or not kind:
        raise ValueError("kind must be a non-empty string")
    if "v" in fields:
        raise ValueError("'v' is reserved for the envelope version")
    msg = {"v": ENVELOPE_VERSION, "kind": kind}
    msg.update({k: _encode_value(x) for k, x in fields.items()})
    return msgpack.packb(msg, use_bin_type=True)


_DEFAULT = object()


def _payload_bytes(payload: Any, max_bytes: int | None = None, kind: str | None = None) -> bytes:
    """The payload's bytes; ``too_large`` (before any copy) when it is longer than ``max_bytes``."""
    if isinstance(payload, (bytes, bytearray, memoryview)):
        n = len(payload)
    elif callable(getattr(payload, "to_bytes", None)):  # zenoh.ZBytes: its length without copying it
        n = len(payload)
    else:
        raise WireError("not_msgpack", f"payload must be bytes, got {type(payload).__name__}")
    if max_bytes is not None and n > max_bytes:
        raise WireError("too_large", f"{kind or 'message'} of {n} bytes exceeds its cap of {max_bytes}")
    return payload if isinstance(payload, (bytes, bytearray, memoryview)) else payload.to_bytes()


def decode(payload: Any, expect_kind: str | None = None, schema: Mapping[str, Any] | None | object = _DEFAULT,
           *, max_bytes: int | None = None) -> dict[str, Any]:
    """Validate and decode one envelope.

    ``payload``: bytes or a ``zenoh.ZBytes``.  ``expect_kind``: refuse other kinds.
    ``schema``: field specs; left out, the registered ``SCHEMAS[kind]`` (if any); ``None``
    or ``{}`` checks only the envelope.  ``max_bytes``: the payload's cap, checked before it is
    copied or unpacked (``too_large``); left out, ``MAX_PAYLOAD_BYTES[expect_kind]`` (or
    ``DEFAULT_MAX_PAYLOAD``); without ``expect_kind``, the largest cap of any kind. Returns the
    message dict (array fields decoded, absent optional fields set to their default).
    """
    if max_bytes is None:
        max_bytes = (MAX_PAYLOAD_BYTES.get(expect_kind, DEFAULT_MAX_PAYLOAD) if expect_kind is not None
                     else max(MAX_PAYLOAD_BYTES.values()))
    raw = _payload_bytes(payload, max_bytes, expect_kind)
    try:
        msg = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except msgpack.ExtraData:
        raise WireError("not_msgpack", "not one msgpack object: trailing bytes") from None
    except Exception as e:
        what = "truncated msgpack" if "incomplete" in str(e).lower() else f"not msgpack ({type(e).__name__})"
        raise WireError("not_msgpack", what) from None
    if not isinstance(msg, dict):
        raise WireError("not_a_map", f"envelope is a {type(msg).__name__}, not a map")
    v = msg.get("v")
    if v is None:
        raise WireError("wrong_version", "envelope has no version field 'v'")
    if v != ENVELOPE_VERSION or isinstance(v, bool):
        raise WireError("wrong_version", f"envelope version {v!r}, this build speaks {ENVELOPE_VERSION}")
    kind = msg.get("kind")
    if not isinstance(kind, str):
        raise WireError("wrong_kind", "envelope has no string 'kind'")
    if expect_kind is not None and kind != expect_kind:
        raise WireError("wrong_kind", f"kind {kind!r}, expected {expect_kind!r}")
    if schema is _DEFAULT:
        schema = SCHEMAS.get(kind)
    if schema:
        for name, spec in schema.items():
            if name not in msg:
                if isinstance(spec, Opt):
                    msg[name] = spec.default
                    continue
                raise WireError("missing_field", f"{kind}: missing field {name!r}")
            msg[name] = _check(name, spec, msg[name])
    return msg


# --------------------------------------------------------------------------- refusals
class RejectCounter:
    """Thread-safe ``reason -> count`` for "refused and counted" (zenoh callbacks run on
    zenoh's threads and swallow exceptions, so they must count, not raise)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def inc(self, reason: str, n: int = 1) -> int:
        with self._lock:
            c = self._counts.get(reason, 0) + n
            self._counts[reason] = c
            return c

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts.get(reason, 0)

    def get(self, reason: str, default: int = 0) -> int:
        with self._lock:
            return self._counts.get(reason, default)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def reset(self) -> dict[str, int]:
        with self._lock:
            out, self._counts = self._counts, {}
            return out

    def __repr__(self) -> str:
        return f"RejectCounter({self.snapshot()})"


def safe_callback(fn: Callable[..., Any], counter: RejectCounter, *, name: str | None = None,
                  logger: logging.Logger | None = None) -> Callable[..., None]:
    """Wrap a zenoh callback: a :class:`WireError` counts under its ``reason``, any other
    exception under ``"callback_error:<Type>"``; the first of each reason is logged."""
    lg = logger or log
    label = name or getattr(fn, "__name__", "callback")

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except WireError as e:
            if counter.inc(e.reason) == 1:
                lg.warning("%s refused a message (%s): %s", label, e.reason, e)
        except Exception as e:  # noqa: BLE001 - zenoh would swallow it silently
            if counter.inc(f"callback_error:{type(e).__name__}") == 1:
                lg.exception("%s raised %s: %s", label, type(e).__name__, e)

    return wrapper
