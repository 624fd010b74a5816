"""Durable store of the offered target features (the adaptation service's collection).

One SQLite database (``sqlite3``, standard library) with a rollback journal, one row per accepted offer::

    offers(seq INTEGER PRIMARY KEY, frame, device, f BLOB, crc, t)   UNIQUE(frame, device)

``f`` is the feature as little-endian float16 bytes; ``crc`` is a CRC-32 of
``(frame, device, f)``, checked whenever a row is read. No label is ever stored.

* **Durability.** :meth:`OfferStore.add` returns True only once the row's transaction has
  committed, so an acknowledged offer survives the process being killed (SIGKILL; tested by
  the emulator's fault tests). A committed row lives in the database file itself
  (``journal_mode=TRUNCATE``), not in a write-ahead log: WAL frames are checksummed in a chain,
  so one damaged frame made SQLite drop every later commit, silently (bench/faults.py found it;
  tests/test_store_durability.py). With ``fsync=True`` (the default) the database runs
  ``synchronous=FULL``: SQLite syncs the journal and the database at every commit, which by
  SQLite's documentation also keeps it through an OS crash or power loss (not tested here); the
  price is a few fsyncs per offer (the emulator offers a few dozen a second). ``fsync=False``
  runs ``synchronous=NORMAL``: as safe against a killed process, but the last commits may be lost
  on a power failure. A read-only opening of a store whose writer was killed in the middle of a
  commit (a hot journal) reads a copy with that commit rolled back, never touching the store.
* **Failed writes.** A write that fails (disk full, I/O error) is rolled back by SQLite, counted
  in ``write_errors`` and reported as :class:`StoreWriteError`; nothing is acknowledged and no
  earlier record is touched. Once space is free again writes go on.
* **Damage.** Opening the store reads every row: a row whose checksum or size is wrong is
  dropped and counted (``corrupt_records``), and only that row is lost; the others are kept. If
  SQLite itself reports a damaged page, the rows it can still read are copied into a fresh
  database (the damaged file is kept beside it as ``*.damaged-<time>``) and the unreadable rows
  are counted as corrupt.

:meth:`OfferStore.clear` forgets every offer (the adaptation service restarts its collection
when the target domain drifted). Samples are deduplicated by ``(frame, device)``. A target *sample* is a frame for which all K
devices' features are in: ``[K, a_in]``, in the order the samples completed.

* **Bounds.** At most ``max_incomplete`` frames wait for their missing devices: beyond that the
  lowest incomplete frame is dropped (its rows deleted, counted in ``evicted_incomplete``), and
  :meth:`OfferStore.evict_incomplete_before` drops the ones that got too old. Once
  ``max_samples`` samples are complete, offers of new frames are refused (:class:`StoreFull`);
  a *rolling* store (``rolling=True``, the adaptation service's continuous collection) instead
  forgets its oldest complete sample whenever a new one completes beyond ``max_samples``
  (counted in ``evicted_oldest``): it holds the most recent ones. So the store never holds more than ``(max_samples + max_incomplete) * K`` rows of
  ``2 * a_in`` bytes (plus SQLite's overhead).
:meth:`OfferStore.import_legacy_log` reads the offer log of earlier versions (``offers.log``),
skipping damaged records and resynchronising on the next valid one.
"""

from __future__ import annotations

import logging
import os
import shutil
import sqlite3
import struct
import tempfile
import threading
import time
import zlib
from pathlib import Path

import msgpack
import numpy as np

log = logging.getLogger(__name__)

OFFERS_FILE = "offers.sqlite"  # the store's file name inside the adaptation service's state directory
LEGACY_FILE = "offers.log"  # the hand-made log of earlier versions (imported once)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS offers (
    seq INTEGER PRIMARY KEY,
    frame INTEGER NOT NULL,
    device INTEGER NOT NULL,
    f BLOB NOT NULL,
    crc INTEGER NOT NULL,
    t REAL NOT NULL,
    UNIQUE (frame, device)
);
CREATE TABLE IF NOT EXISTS meta (k TEXT PRIMARY KEY, v TEXT NOT NULL);
"""
_CHUNK = 512


class StoreWriteError(OSError):
    """An offer could not be written (disk full, I/O error); it was not stored."""


class StoreFull(Exception):
    """The store holds ``max_samples`` complete samples: offers of new frames are refused."""


def row_crc(frame: int, device: int, blob: bytes) -> int:
    return zlib.crc32(struct.pack("<qq", int(frame), int(device)) + bytes(blob))


class OfferStore:
    def __init__(self, path: Path, num_devices: int, feature_dim: int, fsync: bool = True,
                 readonly: bool = False, max_samples: int | None = None, max_incomplete: int = 1024,
                 rolling: bool = False) -> None:
        self.path = Path(path)
        self.K, self.a_in = int(num_devices), int(feature_dim)
        self.fsync = fsync
        self.readonly = readonly
        self.max_samples = None if max_samples is None else int(max_samples)
        self.max_incomplete = int(max_incomplete)
        self.rolling = bool(rolling)
        if self.rolling and self.max_samples is None:
            raise ValueError("a rolling store needs max_samples")
        if self.max_incomplete < 1:
            raise ValueError(f"max_incomplete must be >= 1, got {max_incomplete}")
        self._lock = threading.Lock()
        self._have: dict[int, int] = {}  # frame -> bit mask of the devices whose offer is stored
        self._complete: list[int] = []
        self.records = 0
        self.duplicates = 0
        self.corrupt_records = 0
        self.write_errors = 0
        self.evicted_incomplete = 0
        self.refused_full = 0
        self.evicted_oldest = 0
        self._incomplete: set[int] = set()
        self.rebuilt_from: Path | None = None
        self._conn: sqlite3.Connection | None = None
        self._copy_dir: str | None = None  # read-only opening after a crash mid-commit: a rolled-back copy
        if readonly and not self.path.exists():
            return
        if not readonly:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._conn = self._connect()
        self._replay()

    # -- open --------------------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection:
        if self.readonly:
            journal = Path(f"{self.path}-journal")
            if journal.exists() and journal.stat().st_size > 0:  # the writer died mid-commit (a hot journal)
                self._copy_dir = tempfile.mkdtemp(prefix="offer-store-")
                for p in (self.path, journal):
                    shutil.copyfile(p, Path(self._copy_dir) / p.name)
                # read-write on the copy: SQLite rolls the unfinished commit back there
                return sqlite3.connect(str(Path(self._copy_dir) / self.path.name), timeout=30, isolation_level=None,
                                       check_same_thread=False)
            conn = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True, timeout=30,
                                   isolation_level=None, check_same_thread=False)
            return conn
        conn = sqlite3.connect(str(self.path), timeout=30, isolation_level=None, check_same_thread=False)
        # a rollback journal, not WAL: a committed row is in the database file (module docstring);
        # a store of earlier versions in WAL mode is converted (its log checkpointed first)
        conn.execute("PRAGMA journal_mode=TRUNCATE")
        conn.execute(f"PRAGMA synchronous={'FULL' if self.fsync else 'NORMAL'}")
        conn.executescript(_SCHEMA)
        for k, v in (("num_devices", self.K), ("feature_dim", self.a_in)):
            row = conn.execute("SELECT v FROM meta WHERE k = ?", (k,)).fetchone()
            if row is None:
                conn.execute("INSERT INTO meta(k, v) VALUES (?, ?)", (k, str(v)))
            elif int(row[0]) != v:
                conn.close()
                raise ValueError(f"offer store {self.path} holds {k} = {row[0]}, expected {v}")
        return conn

    def _good(self, frame, device, blob, crc) -> bool:
        return (isinstance(frame, int) and isinstance(device, int) and isinstance(blob, bytes)
                and 0 <= device < self.K and len(blob) == 2 * self.a_in and row_crc(frame, device, blob) == crc)

    def _scan(self) -> tuple[list[tuple], list[int], bool]:
        """(good rows (seq, frame, device), seqs of bad rows, whether SQLite reported damage)."""
        conn = self._conn
        good, bad, damaged = [], [], False
        try:
            hi = conn.execute("SELECT max(seq) FROM offers").fetchone()[0] or 0
        except sqlite3.DatabaseError:
            hi, damaged = None, True
        last = 0
        while True:
            try:
                rows = conn.execute("SELECT seq, frame, device, f, crc FROM offers WHERE seq > ? ORDER BY seq LIMIT ?",
                                    (last, _CHUNK)).fetchall()
            except sqlite3.DatabaseError:  # a damaged page: probe the rows one by one past it
                damaged = True
                rows, misses, s = [], 0, last
                limit = hi if hi is not None else last + 1_000_000
                while s < limit and len(rows) < _CHUNK and misses < 100_000:
                    s += 1
                    try:
                        r = conn.execute("SELECT seq, frame, device, f, crc FROM offers WHERE seq = ?", (s,)).fetchone()
                    except sqlite3.DatabaseError:
                        bad.append(s)
                        misses += 1
                        continue
                    if r is None:
                        misses += 1
                    else:
                        rows.append(r)
                        misses = 0
                if not rows:
                    break
                last = s
            else:
                if not rows:
                    break
                last = rows[-1][0]
            for seq, frame, device, blob, crc in rows:
                if self._good(frame, device, blob, crc):
                    good.append((seq, frame, device))
                else:
                    bad.append(seq)
        return good, bad, damaged

    def _replay(self) -> None:
        good, bad, damaged = self._scan()
        self.corrupt_records = len(bad)
        if bad:
            log.warning("offer store %s: %d damaged record(s) dropped (seq %s), %d kept", self.path, len(bad),
                        bad[:10], len(good))
        if not self.readonly and damaged:
            self._rebuild([s for s, _, _ in good])
        elif not self.readonly and bad:
            self._conn.executemany("DELETE FROM offers WHERE seq = ?", [(s,) for s in bad])
        for _, frame, device in good:
            self._index(frame, device)
        if len(self._incomplete) > self.max_incomplete:
            self._drop(sorted(self._incomplete)[:len(self._incomplete) - self.max_incomplete])
        if self.rolling and len(self._complete) > self.max_samples and not self.readonly:
            self._forget_oldest(len(self._complete) - self.max_samples)
        log.info("offer store %s: %d records, %d complete samples", self.path, self.records, len(self._complete))

    def _rebuild(self, seqs: list[int]) -> None:
        """Copy the readable rows into a fresh database and swap it in (keeps the damaged file)."""
        tmp = self.path.with_name(self.path.name + ".rebuild")
        for p in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm"), Path(f"{tmp}-journal")):
            p.unlink(missing_ok=True)
        new = sqlite3.connect(str(tmp), isolation_level=None)
        new.executescript(_SCHEMA)
        new.execute("BEGIN")
        new.executemany("INSERT INTO meta(k, v) VALUES (?, ?)", [("num_devices", str(self.K)),
                                                                 ("feature_dim", str(self.a_in))])
        for s in seqs:
            r = self._conn.execute("SELECT seq, frame, device, f, crc, t FROM offers WHERE seq = ?", (s,)).fetchone()
            new.execute("INSERT INTO offers(seq, frame, device, f, crc, t) VALUES (?, ?, ?, ?, ?, ?)", r)
        new.execute("COMMIT")
        new.close()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        self._conn.close()
        self.rebuilt_from = self.path.with_name(f"{self.path.name}.damaged-{int(time.time())}")
        os.replace(self.path, self.rebuilt_from)
        for suffix in ("-wal", "-shm", "-journal"):
            Path(f"{self.path}{suffix}").unlink(missing_ok=True)
        os.replace(tmp, self.path)
        dfd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
        log.warning("offer store %s: damaged database rebuilt from %d readable rows (damaged copy: %s)",
                    self.path, len(seqs), self.rebuilt_from)
        self._conn = self._connect()

    def _index(self, frame: int, device: int) -> bool:
        mask = self._have.get(frame, 0)
        bit = 1 << device
        if mask & bit:
            return False
        mask |= bit
        self._have[frame] = mask
        self.records += 1
        if mask == (1 << self.K) - 1:
            self._complete.append(frame)
            self._incomplete.discard(frame)
        else:
            self._incomplete.add(frame)
        return True

    def _drop(self, frames: list[int]) -> None:
        """Forget incomplete frames (memory and rows). Caller holds the lock."""
        if not frames:
            return
        if self._conn is not None and not self.readonly:
            try:
                for i in range(0, len(frames), _CHUNK):
                    part = frames[i:i + _CHUNK]
                    self._conn.execute(f"DELETE FROM offers WHERE frame IN ({','.join('?' * len(part))})", part)
            except sqlite3.Error as exc:  # rows left behind are dropped again at the next open
                log.warning("offer store %s: could not delete %d stale frames: %s", self.path, len(frames), exc)
        for fr in frames:
            self.records -= bin(self._have.pop(fr, 0)).count("1")
            self._incomplete.discard(fr)
        self.evicted_incomplete += len(frames)

    def evict_incomplete_before(self, frame: int) -> int:
        """Drop the incomplete frames below ``frame`` (too old to complete); how many."""
        with self._lock:
            old = sorted(f for f in self._incomplete if f < frame)
            self._drop(old)
        return len(old)

    # -- API ---------------------------------------------------------------------------------
    def has(self, frame: int, device: int) -> bool:
        with self._lock:
            return bool(self._have.get(frame, 0) >> device & 1)

    def add(self, frame: int, device: int, f: np.ndarray) -> bool:
        """Persist one offer unless (frame, device) is already in; True if new.

        True means committed (durably, see the module docstring). A failed write raises
        :class:`StoreWriteError` and stores nothing."""
        frame, device = int(frame), int(device)
        if not 0 <= device < self.K:
            raise ValueError(f"device {device} outside 0..{self.K - 1}")
        f16 = np.ascontiguousarray(f, dtype=np.float16)
        if f16.shape != (self.a_in,):
            raise ValueError(f"feature of shape {f16.shape}, expected ({self.a_in},)")
        if self.readonly or self._conn is None:
            raise RuntimeError("the offer store was opened read-only")
        blob = f16.astype("<f2").tobytes()
        with self._lock:
            have = self._have.get(frame, 0)
            if have >> device & 1:
                self.duplicates += 1
                return False
            if not have and not self.rolling and self.max_samples is not None and len(self._complete) >= self.max_samples:
                self.refused_full += 1
                raise StoreFull(f"{len(self._complete)} samples collected (the cap): offer of new frame {frame} refused")
            row = (frame, device, blob, row_crc(frame, device, blob), time.time())
            try:
                try:
                    self._conn.execute("INSERT INTO offers(frame, device, f, crc, t) VALUES (?, ?, ?, ?, ?)", row)
                except sqlite3.OperationalError:
                    # disk full or I/O error: the statement was rolled back. Move a write-ahead
                    # log left by an earlier version into the database and try once more.
                    self._checkpoint()
                    self._conn.execute("INSERT INTO offers(frame, device, f, crc, t) VALUES (?, ?, ?, ?, ?)", row)
            except sqlite3.IntegrityError:  # on disk already (another writer): not ours to count twice
                self.duplicates += 1
                return False
            except sqlite3.Error as exc:
                self.write_errors += 1
                if self.write_errors == 1 or self.write_errors % 100 == 0:
                    log.warning("offer store %s: write failed (%s); %d failed writes so far", self.path, exc,
                                self.write_errors)
                raise StoreWriteError(f"offer ({frame}, {device}) not stored: {exc}") from None
            new = self._index(frame, device)
            if len(self._incomplete) > self.max_incomplete:  # the lowest incomplete frames go
                self._drop(sorted(self._incomplete)[:len(self._incomplete) - self.max_incomplete])
            if self.rolling and len(self._complete) > self.max_samples:  # the oldest samples go
                self._forget_oldest(len(self._complete) - self.max_samples)
            return new

    def _forget_oldest(self, n: int) -> None:
        """Forget the ``n`` oldest complete samples (rows and indices). Caller holds the lock. A
        failed delete leaves the rows on disk (dropped from the index all the same, and again at
        the next open if the cap still holds)."""
        old, self._complete = self._complete[:n], self._complete[n:]
        try:
            for i in range(0, len(old), _CHUNK):
                part = old[i:i + _CHUNK]
                self._conn.execute(f"DELETE FROM offers WHERE frame IN ({','.join('?' * len(part))})", part)
        except sqlite3.Error as exc:
            log.warning("offer store %s: could not delete %d old samples: %s", self.path, len(old), exc)
        for fr in old:
            self.records -= bin(self._have.pop(fr, 0)).count("1")
        self.evicted_oldest += len(old)

    def clear(self) -> int:
        """Forget every offer (rows and indices; the collection restarts: a domain drift); how many
        rows went. A failed delete raises :class:`StoreWriteError` and forgets nothing."""
        with self._lock:
            if self.readonly or self._conn is None:
                raise RuntimeError("the offer store was opened read-only")
            try:
                self._conn.execute("DELETE FROM offers")
            except sqlite3.Error as exc:
                self.write_errors += 1
                raise StoreWriteError(f"offer store not cleared: {exc}") from None
            n = self.records
            self._have.clear()
            self._complete.clear()
            self._incomplete.clear()
            self.records = 0
            return n

    def _checkpoint(self) -> None:
        try:
            self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
        except sqlite3.Error as exc:
            log.debug("offer store %s: checkpoint failed: %s", self.path, exc)

    def keys(self) -> set[tuple[int, int]]:
        with self._lock:
            return {(fr, d) for fr, m in self._have.items() for d in range(self.K) if m >> d & 1}

    @property
    def num_complete(self) -> int:
        with self._lock:
            return len(self._complete)

    def samples(self, limit: int | None = None, newest: bool = False) -> tuple[np.ndarray, list[int]]:
        """Complete samples ``[N, K, a_in]`` float32 (in collection order) and their frame ids:
        the first ``limit`` (all when None), or the last ``limit`` when ``newest``.

        Rows are checksummed again as they are read; a frame with a row damaged since the store
        was opened is left out (and the row counted in ``corrupt_records``)."""
        with self._lock:
            frames = list(self._complete if limit is None else
                          self._complete[-limit:] if newest else self._complete[:limit])
            got: dict[int, dict[int, np.ndarray]] = {}
            if self._conn is not None:
                for i in range(0, len(frames), _CHUNK):
                    part = frames[i:i + _CHUNK]
                    q = f"SELECT frame, device, f, crc FROM offers WHERE frame IN ({','.join('?' * len(part))})"
                    for frame, device, blob, crc in self._conn.execute(q, part):
                        if self._good(frame, device, blob, crc):
                            got.setdefault(frame, {})[device] = np.frombuffer(blob, "<f2")
                        else:
                            self.corrupt_records += 1
            frames = [fr for fr in frames if len(got.get(fr, {})) == self.K]
        if not frames:
            return np.zeros((0, self.K, self.a_in), np.float32), []
        x = np.stack([np.stack([got[fr][k] for k in range(self.K)]) for fr in frames])
        return x.astype(np.float32), frames

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"offers": self.records, "samples": len(self._complete), "duplicates": self.duplicates,
                    "corrupt_records": self.corrupt_records, "write_errors": self.write_errors,
                    "incomplete_frames": len(self._incomplete), "evicted_incomplete": self.evicted_incomplete,
                    "refused_full": self.refused_full, "evicted_oldest": self.evicted_oldest}

    # -- the log of earlier versions ----------------------------------------------------------
    def import_legacy_log(self, path: Path) -> dict[str, int]:
        """Import an ``offers.log`` of earlier versions (``b"OF" | u32 len | u32 crc32 | msgpack``).

        A damaged record is skipped and counted; the scan resynchronises on the next record whose
        header and CRC check out. Returns ``{"imported", "duplicates", "corrupt"}``."""
        head = struct.Struct("<2sII")
        data = Path(path).read_bytes()
        out = {"imported": 0, "duplicates": 0, "corrupt": 0}
        off, in_gap = 0, False
        while off + head.size <= len(data):
            magic, n, crc = head.unpack_from(data, off)
            body = data[off + head.size: off + head.size + n]
            rec = None
            if magic == b"OF" and len(body) == n and zlib.crc32(body) == crc:
                try:
                    m = msgpack.unpackb(body, raw=False)
                    f = np.frombuffer(m["f"], dtype=np.dtype(m["dtype"]).newbyteorder("<"))
                    if f.shape == (self.a_in,):
                        rec = (int(m["frame"]), int(m["device"]), f)
                except Exception:  # noqa: BLE001 - a damaged record: skip it
                    rec = None
            if rec is None:
                if not in_gap:
                    out["corrupt"] += 1
                    in_gap = True
                nxt = data.find(b"OF", off + 1)
                if nxt < 0:
                    break
                off = nxt
                continue
            in_gap = False
            try:
                new = 0 <= rec[1] < self.K and self.add(*rec)
            except ValueError:
                new = False
            out["imported" if new else "duplicates"] += 1
            off += head.size + n
        if off < len(data) and not in_gap:  # a torn tail shorter than a record header
            out["corrupt"] += 1
        self.corrupt_records += out["corrupt"]
        log.info("offer store %s: imported %s from %s", self.path, out, path)
        return out

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            if self._copy_dir is not None:
                shutil.rmtree(self._copy_dir, ignore_errors=True)
                self._copy_dir = None
