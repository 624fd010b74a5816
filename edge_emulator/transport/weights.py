"""Signed weight bundles (adapter -> devices / server).

A bundle is one envelope of kind ``"weights"``::

    {"v": 1, "kind": "weights",
     "version": int, "party": str,            # unsigned routing hints, must equal the header's
     "alg": "hmac-sha256",
     "header": str,                           # canonical JSON, signed: bundle format, version,
                                              #   party, sha256, n_bytes, meta and, when given,
                                              #   system (id), base (the base checkpoint's
                                              #   digest), rollout (the rollout's random id)
     "sig": bytes[32],                        # HMAC-SHA256(key, DOMAIN | len(header) | header | tensors)
     "tensors": bytes}                        # safetensors file (never pickle)

``party`` names the receiver: ``"server"`` or ``"device/<k>"`` (:func:`device_party`).
:func:`unpack_bundle` refuses anything it cannot fully verify with :class:`BundleRejected`
(``reason`` codes: ``envelope``, ``no_signature``, ``unknown_signature``, ``bad_header``,
``sha256_mismatch``, ``bad_signature``, ``wrong_party``, ``wrong_system``, ``wrong_base``,
``stale_version``, ``unparseable``, ``missing_tensors``, ``extra_tensors``, ``wrong_shape``,
``non_finite``). A bundle signed for another system id or another base checkpoint
(``system=`` / ``base=`` of :func:`unpack_bundle`) is refused: a bundle of one deployment never
goes live in another.

Publish with :func:`publish_bundle` (``CongestionControl.BLOCK``: with zenoh's default DROP a
large put is silently lost).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import re
import warnings
from collections.abc import Mapping
from typing import Any, Callable

from .envelope import WireError, decode, encode
from .keys import SettingError

__all__ = [
    "BUNDLE_FORMAT",
    "INSECURE_DEV_KEY",
    "SIG_ALG",
    "BundleRejected",
    "device_party",
    "load_key",
    "read_key_file",
    "pack_bundle",
    "publish_bundle",
    "state_digest",
    "unpack_bundle",
]

log = logging.getLogger(__name__)

BUNDLE_FORMAT = 1
SIG_ALG = "hmac-sha256"
_DOMAIN = b"edge-emulator/weights-bundle/v1\x00"
MIN_KEY_BYTES = 16
#: Only returned by ``load_key(..., allow_insecure_default=True)``; anyone can forge with it.
INSECURE_DEV_KEY = b"edge-emulator-INSECURE-dev-key-do-not-deploy"


class BundleRejected(WireError):
    """A weight bundle failed verification; ``reason`` says which check."""


def device_party(k: int) -> str:
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise ValueError(f"device index must be a non-negative int, got {k!r}")
    return f"device/{k}"


def _check_party(party: Any) -> str:
    if not isinstance(party, str) or not re.fullmatch(r"[A-Za-z0-9_.\-]+(?:/[A-Za-z0-9_.\-]+)*", party):
        raise ValueError(f"bad party {party!r}: use 'server' or 'device/<k>'")
    return party


def _canonical_header(*, version: int, party: str, sha256: str, n_bytes: int, meta: Mapping[str, Any],
                      context: Mapping[str, str] | None = None) -> str:
    doc = {"bundle": BUNDLE_FORMAT, "alg": SIG_ALG, "version": version, "party": party,
           "sha256": sha256, "n_bytes": n_bytes, "meta": meta}
    doc.update({k: v for k, v in (context or {}).items() if v is not None})
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def _mac(key: bytes, header: str, tensors: bytes) -> bytes:
    h = header.encode("ascii")
    m = hmac.new(key, digestmod=hashlib.sha256)
    m.update(_DOMAIN)
    m.update(len(h).to_bytes(8, "big"))
    m.update(h)
    m.update(tensors)
    return m.digest()


def _check_key(key: Any) -> bytes:
    if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
        raise SettingError(f"signing key must be >= {MIN_KEY_BYTES} bytes (see load_key)")
    return bytes(key)


def pack_bundle(state: Mapping[str, Any], *, version: int, party: str, key: bytes,
                meta: Mapping[str, Any] | None = None, system: str | None = None, base: str | None = None,
                rollout: str | None = None) -> bytes:
    """Serialize (safetensors), hash, sign and wrap ``state`` for ``party``.

    ``system`` (the system id), ``base`` (digest of the base checkpoint, :func:`state_digest`)
    and ``rollout`` (the rollout's id) go into the signed header."""
    import torch
    from safetensors.torch import save

    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise ValueError(f"version must be a non-negative int, got {version!r}")
    _check_party(party)
    key = _check_key(key)
    meta = dict(meta or {})
    tensors: dict[str, torch.Tensor] = {}
    for name, t in state.items():
        if not isinstance(name, str) or not isinstance(t, torch.Tensor):
            raise TypeError(f"state must map str -> torch.Tensor; {name!r} is {type(t).__name__}")
        tensors[name] = t.detach().to("cpu").contiguous()
    try:
        blob = save(tensors)
    except RuntimeError:  # shared storage (tied weights): give each tensor its own
        blob = save({k: v.clone() for k, v in tensors.items()})
    sha = hashlib.sha256(blob).hexdigest()
    try:
        header = _canonical_header(version=version, party=party, sha256=sha, n_bytes=len(blob), meta=meta,
                                   context={"system": system, "base": base, "rollout": rollout})
    except (TypeError, ValueError) as e:
        raise ValueError(f"bundle meta must be JSON-serializable and finite: {e}") from None
    return encode("weights", version=version, party=party, alg=SIG_ALG, header=header,
                  sig=_mac(key, header, blob), tensors=blob)


def meta_a_out(meta: Mapping[str, Any], base: int, limit: int) -> int:
    """The compressed size ``a_out`` a bundle's signed meta names (a round with a larger CR sets
    ``a_out``; absent: ``base``), within ``1 .. limit`` (CR <= 1); ``ValueError`` otherwise."""
    a = meta.get("a_out", base)
    if isinstance(a, bool) or not isinstance(a, int) or not 1 <= a <= limit:
        raise ValueError(f"a_out {a!r:.20} outside 1..{limit}")
    return a


def unpack_bundle(payload: Any, *, key: bytes, expected_shapes: Mapping[str, tuple] | Callable | None = None,
                  party: str | None = None, min_version: int | None = None, system: str | None = None,
                  base: str | None = None, max_bytes: int | None = None) -> tuple[int, dict[str, Any], dict[str, Any]]:
    """Verify a bundle; return ``(version, state, meta)`` or raise :class:`BundleRejected`.

    ``expected_shapes``: exact tensor names and shapes (e.g. ``{k: tuple(v.shape) for k, v in
    model.state_dict().items()}``), or a callable ``meta -> shapes`` applied to the *signed* meta
    once the signature checked out (a version whose CR differs names its ``a_out`` there; a
    ``ValueError`` from it refuses the bundle as ``wrong_shape``).  ``party``: the receiver's own party name.
    ``min_version``: refuse older versions (replayed bundles). ``system`` / ``base``: refuse a
    bundle whose signed header names another system id / base checkpoint digest (or none).
    ``max_bytes``: the payload's cap, checked before it is copied (``too_large``; default: the
    ``weights`` kind's, 64 MiB).
    """
    import torch

    key = _check_key(key)
    try:
        msg = decode(payload, "weights", max_bytes=max_bytes)
    except BundleRejected:
        raise
    except WireError as e:
        raise BundleRejected("too_large" if e.reason == "too_large" else "envelope", f"weights envelope: {e}") from None

    if msg.get("sig") is None or msg.get("header") is None:
        raise BundleRejected("no_signature", "bundle is not signed")
    if msg.get("alg") != SIG_ALG:
        raise BundleRejected("unknown_signature", f"unknown signature algorithm {msg.get('alg')!r:.40}")
    header, sig, blob = msg["header"], msg["sig"], msg["tensors"]
    try:
        h = json.loads(header)
        if not isinstance(h, dict) or h.get("bundle") != BUNDLE_FORMAT or h.get("alg") != SIG_ALG:
            raise ValueError("unknown bundle format")
        version, h_party, sha, n_bytes, meta = h["version"], h["party"], h["sha256"], h["n_bytes"], h["meta"]
        if not (isinstance(version, int) and isinstance(h_party, str) and isinstance(sha, str)
                and isinstance(n_bytes, int) and isinstance(meta, dict)):
            raise ValueError("header field types")
    except (ValueError, KeyError, TypeError) as e:
        raise BundleRejected("bad_header", f"bundle header unreadable ({e})") from None

    # integrity first (better diagnostic for corruption), then authenticity
    if len(blob) != n_bytes or not hmac.compare_digest(hashlib.sha256(blob).hexdigest(), sha):
        raise BundleRejected("sha256_mismatch", "tensor bytes do not match the bundle's SHA-256")
    if not hmac.compare_digest(_mac(key, header, blob), sig):
        raise BundleRejected("bad_signature", "HMAC mismatch: wrong key or tampered bundle")
    # signed from here on
    if msg["version"] != version or msg["party"] != h_party:
        raise BundleRejected("bad_header", "unsigned version/party hints differ from the signed header")
    if party is not None and h_party != party:
        raise BundleRejected("wrong_party", f"bundle is for {h_party!r}, this is {party!r}")
    if system is not None and h.get("system") != system:
        raise BundleRejected("wrong_system", f"bundle is for system {h.get('system')!r:.40}, this is {system!r}")
    if base is not None and h.get("base") != base:
        raise BundleRejected("wrong_base", "bundle was made for another base checkpoint")
    if min_version is not None and version < min_version:
        raise BundleRejected("stale_version", f"bundle version {version} < {min_version}")

    from safetensors.torch import load

    try:
        state = load(blob)
    except Exception as e:  # SafetensorError and friends
        raise BundleRejected("unparseable", f"tensors unreadable: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None

    if callable(expected_shapes):  # shapes that follow the signed meta (e.g. a round's larger CR: ``a_out``)
        try:
            expected_shapes = expected_shapes(meta)
        except (ValueError, TypeError) as e:
            raise BundleRejected("wrong_shape", f"bundle meta names no shape this party takes: {e}") from None
    if expected_shapes is not None:
        missing = sorted(set(expected_shapes) - set(state))
        extra = sorted(set(state) - set(expected_shapes))
        if missing:
            raise BundleRejected("missing_tensors", f"bundle lacks {len(missing)} tensors, e.g. {missing[:3]}")
        if extra:
            raise BundleRejected("extra_tensors", f"bundle has {len(extra)} unexpected tensors, e.g. {extra[:3]}")
        for name, shape in expected_shapes.items():
            if tuple(state[name].shape) != tuple(shape):
                raise BundleRejected("wrong_shape", f"tensor {name!r} has shape {tuple(state[name].shape)}, expected {tuple(shape)}")
    for name, t in state.items():
        if (t.is_floating_point() or t.is_complex()) and not bool(torch.isfinite(t).all()):
            raise BundleRejected("non_finite", f"tensor {name!r} holds NaN or inf")
    return version, state, meta


def state_digest(state: Mapping[str, Any]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of ``state`` (sorted by name): the identity
    of a base checkpoint that every party of one deployment computes alike."""
    import torch

    m = hashlib.sha256(b"edge-emulator/state-digest/v1\x00")
    for name in sorted(state):
        t = state[name].detach().to("cpu").contiguous()
        m.update(f"{name}|{t.dtype}|{list(t.shape)}|".encode())
        m.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return m.hexdigest()


def publish_bundle(session: Any, key_expr: str, payload: bytes) -> None:
    """Put a bundle reliably: ``CongestionControl.BLOCK`` (never dropped), low priority so
    per-frame traffic keeps flowing."""
    import zenoh

    session.put(key_expr, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.DATA_LOW)


_HEX_RE = re.compile(r"^(?:[0-9a-fA-F]{2}){16,}$")


CREDENTIAL_NAME = "edge-emu-key"  # systemd: LoadCredential=edge-emu-key:/etc/edge-emu/key


def read_key_file(path: str | os.PathLike) -> str:
    """The key text of a key file, refused (``ValueError``) when group or others may read it,
    unless systemd put it there (``$CREDENTIALS_DIRECTORY``, readable by the unit only)."""
    import stat

    p = os.fspath(path)
    try:
        st = os.stat(p)
        creds = os.environ.get("CREDENTIALS_DIRECTORY")
        in_creds = bool(creds) and os.path.dirname(os.path.abspath(p)) == os.path.abspath(creds)
        if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO) and not in_creds:
            raise SettingError(f"key file {p} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}); "
                             f"chmod 600 it (or use systemd LoadCredential={CREDENTIAL_NAME}:FILE)")
        with open(p, encoding="utf-8") as fh:
            return fh.read().strip()
    except OSError as exc:
        raise SettingError(f"cannot read key file {p}: {exc.strerror}") from None


def load_key(config_value: str | bytes | None = None, env_var: str = "EDGE_EMU_KEY", *,
             allow_insecure_default: bool = False, key_file: str | os.PathLike | None = None) -> bytes:
    """The weight-signing key, from the first of: ``config_value`` (``--key``: visible in the
    process list, for tests), ``key_file`` (``--key-file``), the systemd credential
    ``$CREDENTIALS_DIRECTORY/edge-emu-key`` (``LoadCredential=``), ``$<env_var>_FILE``, and
    ``$<env_var>`` (the environment of a process is readable in ``/proc/PID/environ`` and is
    inherited by its children: prefer a file).

    A key file must not be readable by group or others (:func:`read_key_file`).
    Formats: ``hex:<hex>``, ``text:<utf-8>``, or bare (hex if it is >= 32 hex digits of even
    length, else utf-8 text).  At least 16 bytes.  With nothing configured, ``ValueError``;
    unless ``allow_insecure_default``, which returns :data:`INSECURE_DEV_KEY` with a warning
    (for local demos only: anyone can sign with it).
    """
    source = "config"
    value: str | bytes | None = config_value
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    if value is None or value == "":
        candidates = [(key_file, "--key-file")]
        if creds:
            candidates.append((os.path.join(creds, CREDENTIAL_NAME), f"credential {CREDENTIAL_NAME}"))
        candidates.append((os.environ.get(f"{env_var}_FILE") or None, f"${env_var}_FILE"))
        for path, what in candidates:
            if path is None or (what.startswith("credential") and not os.path.exists(path)):
                continue
            value, source = read_key_file(path), f"{what} ({os.fspath(path)})"
            break
        else:
            value, source = os.environ.get(env_var) or None, f"${env_var}"
    if value is None:
        if allow_insecure_default:
            warnings.warn("no weight-signing key configured; using the INSECURE built-in dev key", stacklevel=2)
            log.warning("no weight-signing key configured (%s); using the INSECURE built-in dev key", env_var)
            return INSECURE_DEV_KEY
        raise SettingError(f"no weight-signing key: give --key-file FILE (mode 0600), systemd LoadCredential="
                         f"{CREDENTIAL_NAME}:FILE, or set ${env_var}_FILE or ${env_var} (hex or text, >= {MIN_KEY_BYTES} bytes)")
    if isinstance(value, (bytes, bytearray)):
        key = bytes(value)
    else:
        s = value.strip()
        if s.startswith("hex:"):
            try:
                key = bytes.fromhex(s[4:])
            except ValueError:
                raise SettingError(f"weight-signing key from {source}: 'hex:' value is not valid hex") from None
        elif s.startswith("text:"):
            key = s[5:].encode("utf-8")
        elif _HEX_RE.match(s):
            key = bytes.fromhex(s)
        else:
            key = s.encode("utf-8")
    if len(key) < MIN_KEY_BYTES:
        raise SettingError(f"weight-signing key from {source} is {len(key)} bytes; need >= {MIN_KEY_BYTES}")
    return key


# --------------------------------------------------------------------------- commits
def _commit_doc(version: int, switch_frame: int, sha256: dict[str, str], context: dict[str, str | None]) -> bytes:
    doc = {"version": version, "switch_frame": switch_frame, "sha256": sha256}
    doc.update({k: v for k, v in context.items() if v is not None})
    return json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()


def commit_signature(key: bytes, version: int, switch_frame: int, sha256: dict[str, str], *,
                     system: str | None = None, base: str | None = None, rollout: str | None = None) -> bytes:
    doc = _commit_doc(version, switch_frame, sha256, {"system": system, "base": base, "rollout": rollout})
    return hmac.new(key, b"edge-emulator/commit/v1\x00" + doc, hashlib.sha256).digest()


def check_commit(msg: dict[str, Any], key: bytes, *, system: str | None = None, base: str | None = None) -> None:
    """Raise WireError unless the decoded commit carries a valid signature (and, when given,
    names this ``system`` id and ``base`` checkpoint digest)."""
    sig = msg.get("sig")
    if not isinstance(sig, (bytes, bytearray)):
        raise WireError("no_signature", "commit is not signed")
    if msg["version"] < 0 or msg["switch_frame"] < 0:
        raise WireError("bad_commit", "negative version or switch frame")
    good = commit_signature(key, msg["version"], msg["switch_frame"], dict(msg["sha256"]), system=msg.get("system"),
                            base=msg.get("base"), rollout=msg.get("rollout"))
    if not hmac.compare_digest(good, bytes(sig)):
        raise WireError("bad_signature", "commit HMAC mismatch: wrong key or tampered commit")
    if system is not None and msg.get("system") != system:
        raise WireError("wrong_system", f"commit is for system {msg.get('system')!r:.40}, this is {system!r}")
    if base is not None and msg.get("base") != base:
        raise WireError("wrong_base", "commit was made for another base checkpoint")
