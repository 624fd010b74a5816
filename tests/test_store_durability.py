"""The offer store after a crash with a damaged record (found by bench/faults.py, issue 9).

The store's process is "killed" by copying its files while the store is still open (what a
SIGKILL leaves on disk: no close, no checkpoint). One byte of one acknowledged record is then
flipped in every on-disk copy of it. Only that record may be lost. In SQLite's WAL mode a record
committed recently lives only in the write-ahead log, whose frames are checksummed in a chain:
one damaged frame made SQLite drop it and every later commit, silently (18 of 320 records lost,
``corrupt_records`` 0).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

K, A_IN = 4, 512


def _crashed_copy(src: Path, dst: Path) -> None:
    dst.mkdir()
    for p in src.iterdir():
        if p.is_file():
            shutil.copy(p, dst / p.name)


def _flip_everywhere(folder: Path, needle: bytes) -> int:
    hits = 0
    for p in sorted(folder.iterdir()):
        data = bytearray(p.read_bytes())
        i = data.find(needle)
        while i >= 0:
            data[i + len(needle) // 2] ^= 0x5A
            hits += 1
            i = data.find(needle, i + 1)
        p.write_bytes(bytes(data))
    return hits


@pytest.mark.parametrize("which", ["old", "recent"])
def test_a_damaged_record_after_a_crash_costs_that_record_only(tmp_path, which):
    from edge_emulator.adapter.store import OfferStore

    live = tmp_path / "live"
    rng = np.random.default_rng(0)
    fs = {(fr, k): rng.standard_normal(A_IN).astype(np.float16) for fr in range(80) for k in range(K)}
    s = OfferStore(live / "offers.sqlite", K, A_IN, fsync=False)
    for key, f in fs.items():
        assert s.add(*key, f)  # acknowledged
    crashed = tmp_path / "crashed"
    _crashed_copy(live, crashed)  # what a SIGKILL leaves behind
    s.close()
    victim = (10, 2) if which == "old" else (75, 2)
    assert _flip_everywhere(crashed, fs[victim].astype("<f2").tobytes()) >= 1
    for readonly in (True, False):
        s2 = OfferStore(crashed / "offers.sqlite", K, A_IN, readonly=readonly)
        kept = s2.keys()
        assert kept == set(fs) - {victim}, f"kept {len(kept)} of {len(fs) - 1} undamaged records"
        assert s2.corrupt_records == 1
        s2.close()


def test_read_only_opening_after_a_crash_mid_commit_rolls_it_back_on_a_copy(tmp_path):
    """Killed in the middle of a commit (the database file already changed, a hot journal
    beside it): a read-only opening sees exactly the committed records and leaves the files as
    they were; the writer's next opening rolls the commit back itself."""
    from edge_emulator.adapter.store import OfferStore

    live = tmp_path / "live"
    rng = np.random.default_rng(1)
    fs = {(fr, k): rng.standard_normal(A_IN).astype(np.float16) for fr in range(20) for k in range(K)}
    s = OfferStore(live / "offers.sqlite", K, A_IN, fsync=False)
    for key, f in fs.items():
        assert s.add(*key, f)
    s._conn.execute("PRAGMA cache_size=1")  # spill to the database file before the commit
    s._conn.execute("BEGIN")
    for fr in range(100, 160):
        s._conn.execute("INSERT INTO offers(frame, device, f, crc, t) VALUES (?, 0, ?, 0, 0)",
                        (fr, np.zeros(A_IN, np.float16).tobytes()))
    crashed = tmp_path / "crashed"
    _crashed_copy(live, crashed)
    s._conn.execute("ROLLBACK")
    s.close()
    journal = crashed / "offers.sqlite-journal"
    assert journal.stat().st_size > 0, "no hot journal: the test did not simulate a crash mid-commit"
    before = {p.name: p.read_bytes() for p in crashed.iterdir()}
    ro = OfferStore(crashed / "offers.sqlite", K, A_IN, readonly=True)
    assert ro.keys() == set(fs) and ro.corrupt_records == 0
    assert ro._copy_dir is not None  # it read a rolled-back copy
    ro.close()
    assert {p.name: p.read_bytes() for p in crashed.iterdir()} == before
    rw = OfferStore(crashed / "offers.sqlite", K, A_IN)
    assert rw.keys() == set(fs) and rw.corrupt_records == 0
    rw.close()
