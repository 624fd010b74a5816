"""Typed fast paths of the two hot messages: ``features`` in, ``prediction`` out (msgspec).

The edge server receives one ``features`` envelope per device and frame and publishes one
``prediction`` per frame, so these two dominate its CPU. Both keep the wire format of
:mod:`.envelope` byte for byte (a msgpack map ``{"v", "kind", ...}`` with arrays as
``{"dtype", "shape", "data"}``); only the work differs:

* :class:`FeaturesDecoder` decodes with a msgspec ``Struct`` (type checks in C, the array's
  bytes as a zero-copy ``memoryview``), checks the array against the receiver's ``a_out``
  and returns ``z`` as a read-only ``np.frombuffer`` view: the only copy of ``z`` is the one
  into the server's frame slot. A payload the fast path does not accept is handed to
  :func:`.envelope.decode`, so every refusal carries exactly the reason (and message) of
  the generic decoder; the fast path never accepts a payload the generic decoder refuses.
* :class:`PredictionEncoder` packs prediction dicts with msgspec's encoder (the same map
  :func:`.envelope.encode` writes).
"""

from __future__ import annotations

from typing import Any, Literal

import msgspec
import numpy as np

from .envelope import ENVELOPE_VERSION, MAX_PAYLOAD_BYTES, WireError, _payload_bytes, decode

__all__ = ["Features", "FeaturesDecoder", "PredictionEncoder"]

_F32 = np.dtype("<f4")


class _ArrayWire(msgspec.Struct):
    dtype: str
    shape: list[int]
    data: memoryview


class _FeaturesWire(msgspec.Struct):
    v: int
    kind: Literal["features"]
    frame: int
    device: int
    version: int
    t_capture: float
    t_send: float
    z: _ArrayWire
    label: int | None = None
    pilots: _ArrayWire | None = None


class Features(msgspec.Struct):
    """One decoded ``features`` message; ``z`` a read-only float32 view on the payload."""

    frame: int
    device: int
    version: int
    t_capture: float
    t_send: float
    z: np.ndarray
    label: int | None
    pilots: np.ndarray | None = None  # a digital link's received pilots (channels/pilots.py)


class FeaturesDecoder:
    """``decode(payload) -> Features`` for a receiver that expects ``a_out`` floats.

    Refusals (``WireError``): ``too_large`` before anything is copied (``max_bytes``), every
    reason of :func:`.envelope.decode` for a malformed envelope, and ``wrong_shape`` for a
    well-formed ``z`` of another length than ``a_out``.
    """

    def __init__(self, a_out: int | None, *, max_bytes: int | None = None) -> None:
        self.a_out = None if a_out is None else int(a_out)  # None: the receiver checks the length (per version)
        self.max_bytes = MAX_PAYLOAD_BYTES["features"] if max_bytes is None else int(max_bytes)
        self._dec = msgspec.msgpack.Decoder(_FeaturesWire)

    def _slow(self, raw: Any) -> WireError:
        """The generic decoder's verdict on a payload the fast path refused."""
        try:
            decode(raw, "features", max_bytes=self.max_bytes)
        except WireError as e:
            return e
        return WireError("wrong_type", "features: a field has a type the server does not accept")

    def decode(self, payload: Any) -> Features:
        raw = _payload_bytes(payload, self.max_bytes, "features")
        try:
            m = self._dec.decode(raw)
        except (msgspec.DecodeError, msgspec.ValidationError):
            raise self._slow(raw) from None
        z = m.z
        if (m.v != ENVELOPE_VERSION or z.dtype != "float32" or len(z.shape) != 1
                or len(z.data) != 4 * z.shape[0]):
            raise self._slow(raw)
        if self.a_out is not None and z.shape[0] != self.a_out:
            raise WireError("wrong_shape", f"z has shape {list(z.shape)}, expected [{self.a_out}]")
        pil = m.pilots
        if pil is not None and (pil.dtype != "float32" or len(pil.shape) != 1 or len(pil.data) != 4 * pil.shape[0]
                                or pil.shape[0] > 128):
            raise self._slow(raw)
        return Features(m.frame, m.device, m.version, m.t_capture, m.t_send,
                        np.frombuffer(z.data, dtype=_F32), m.label,
                        None if pil is None else np.frombuffer(pil.data, dtype=_F32))


class PredictionEncoder:
    """``encode(pred) -> bytes``: one ``prediction`` envelope from the server's prediction dict
    (``probs`` a float32 array), the same map :func:`.envelope.encode` writes."""

    def __init__(self) -> None:
        self._enc = msgspec.msgpack.Encoder()

    def encode(self, pred: dict[str, Any]) -> bytes:
        probs = np.ascontiguousarray(pred["probs"], dtype=_F32)
        msg = {"v": ENVELOPE_VERSION, "kind": "prediction"}
        msg.update(pred)
        msg["probs"] = {"dtype": "float32", "shape": [int(probs.shape[0])], "data": probs.tobytes()}
        return self._enc.encode(msg)
