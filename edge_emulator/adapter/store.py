"""Durable store of the offered target features (the adaptation service's collection).

One append-only file ``offers.log``; every accepted offer is one record, written, flushed and
``fsync``-ed before it counts as collected, so a restart (even after SIGKILL) loses no collected
sample. Record layout::

    b"OF" | u32 length | u32 crc32(body) | body

``body`` is msgpack ``{"frame": int, "device": int, "dtype": "float16", "f": bytes}``. Opening
the store replays the file; a torn or corrupt tail (a kill in the middle of a write) fails the
length / CRC check and is cut off. Samples are deduplicated by ``(frame, device)``. A target
*sample* is a frame for which all K devices' features are in: ``[K, a_in]``. No label is ever
stored.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import zlib
from pathlib import Path

import msgpack
import numpy as np

log = logging.getLogger(__name__)

MAGIC = b"OF"
_HEAD = struct.Struct("<2sII")


class OfferStore:
    def __init__(self, path: Path, num_devices: int, feature_dim: int, fsync: bool = True,
                 readonly: bool = False) -> None:
        self.path = Path(path)
        self.K, self.a_in = int(num_devices), int(feature_dim)
        self.fsync = fsync
        self._lock = threading.Lock()
        self._frames: dict[int, dict[int, np.ndarray]] = {}
        self._complete: list[int] = []
        self.records = 0
        self.duplicates = 0
        self.recovered_tail_bytes = 0
        self.readonly = readonly
        self._fh = None
        if not readonly:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._replay()
        if not readonly:
            self._fh = open(self.path, "ab", buffering=0)

    # -- replay ------------------------------------------------------------------------------
    def _replay(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        off = good = 0
        while off + _HEAD.size <= len(data):
            magic, n, crc = _HEAD.unpack_from(data, off)
            body = data[off + _HEAD.size: off + _HEAD.size + n]
            if magic != MAGIC or len(body) != n or zlib.crc32(body) != crc:
                break
            try:
                rec = msgpack.unpackb(body, raw=False)
                f = np.frombuffer(rec["f"], dtype=np.dtype(rec["dtype"]).newbyteorder("<")).astype(np.float16)
                if f.shape != (self.a_in,):
                    raise ValueError("feature size")
                self._add(int(rec["frame"]), int(rec["device"]), f)
            except Exception as exc:  # noqa: BLE001
                log.warning("offer store %s: bad record at byte %d (%s); cutting the tail", self.path, off, exc)
                break
            off += _HEAD.size + n
            good = off
        if good < len(data) and not self.readonly:
            self.recovered_tail_bytes = len(data) - good
            log.warning("offer store %s: dropped a torn tail of %d bytes", self.path, len(data) - good)
            with open(self.path, "r+b") as fh:
                fh.truncate(good)
                fh.flush()
                os.fsync(fh.fileno())
        log.info("offer store %s: %d records, %d complete samples", self.path, self.records, len(self._complete))

    def _add(self, frame: int, device: int, f: np.ndarray) -> bool:
        views = self._frames.setdefault(frame, {})
        if device in views:
            self.duplicates += 1
            return False
        views[device] = f
        self.records += 1
        if len(views) == self.K:
            self._complete.append(frame)
        return True

    # -- API ---------------------------------------------------------------------------------
    def has(self, frame: int, device: int) -> bool:
        with self._lock:
            return device in self._frames.get(frame, {})

    def add(self, frame: int, device: int, f: np.ndarray) -> bool:
        """Persist one offer (durably) unless (frame, device) is already in; True if new."""
        f16 = np.ascontiguousarray(f, dtype=np.float16)
        if f16.shape != (self.a_in,):
            raise ValueError(f"feature of shape {f16.shape}, expected ({self.a_in},)")
        body = msgpack.packb({"frame": int(frame), "device": int(device), "dtype": "float16",
                              "f": f16.astype("<f2").tobytes()}, use_bin_type=True)
        if self._fh is None:
            raise RuntimeError("the offer store was opened read-only")
        with self._lock:
            if device in self._frames.get(frame, {}):
                self.duplicates += 1
                return False
            self._fh.write(_HEAD.pack(MAGIC, len(body), zlib.crc32(body)) + body)
            if self.fsync:
                os.fsync(self._fh.fileno())
            return self._add(int(frame), int(device), f16)

    def keys(self) -> set[tuple[int, int]]:
        with self._lock:
            return {(fr, d) for fr, v in self._frames.items() for d in v}

    @property
    def num_complete(self) -> int:
        with self._lock:
            return len(self._complete)

    def samples(self, limit: int | None = None) -> tuple[np.ndarray, list[int]]:
        """Complete samples ``[N, K, a_in]`` float32 (in collection order) and their frame ids."""
        with self._lock:
            frames = list(self._complete if limit is None else self._complete[:limit])
            x = np.stack([np.stack([self._frames[fr][k] for k in range(self.K)]) for fr in frames]) if frames \
                else np.zeros((0, self.K, self.a_in), np.float16)
        return x.astype(np.float32), frames

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
