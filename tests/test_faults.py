"""Issue 9's fault-injection run, 2 minutes: ``python bench/faults.py --minutes 2``.

Real ``edge-emu`` processes on 127.0.0.1 (router, server, adaptation service, 4 camera devices)
through SIGKILLs and restarts of a device, the server, the router and the adaptation service,
one record of the adapter's store corrupted on disk, the disk filled and freed (a tmpfs: needs
root; the run says ``skipped`` otherwise), a forged frame id, forged status messages and a
bundle + commit of another system. Bounded: the run is killed after 330 s.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def test_two_minutes_of_faults_lose_nothing_and_accept_nothing_forged(tmp_path):
    out = tmp_path / "faults.json"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "faults.py"), "--minutes", "2", "--seed", "1",
                        "--recovery-timeout", "60", "--out", str(out), "--keep", str(tmp_path / "keep")],
                       capture_output=True, text=True, timeout=330, cwd=ROOT)
    assert out.is_file(), f"no result (exit {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    res = json.loads(out.read_text())
    why = f"\n{r.stdout[-2500:]}\n{r.stderr[-2500:]}"
    assert res["acknowledged_samples"] > 0, why
    assert res["acknowledged_samples"] == res["present_samples"], (res["lost_samples"], why)
    assert res["lost_records_of_complete_samples"] == [], why
    assert res["mismatched_version_frames"] == 0, why
    assert res["forged_accepted"] == 0, (res["injections"], why)
    assert res["rollouts_completed"] >= 1, why
    assert set(res["recovery_seconds"]) == {"adapter", "server", "router"} | {
        n for n in res["recovery_seconds"] if n.startswith("device-")}
    assert len(res["recovery_seconds"]) == 4, res["recovery_seconds"]
    assert all(v is not None for v in res["recovery_seconds"].values()), (res["recovery_seconds"], why)
    # the corrupted record was dropped, and it alone; the full disk made writes fail, reported
    assert res["corrupted_record_dropped"] is True, res["corrupted_record"]
    if not isinstance(res["disk_full"], str):
        assert res["disk_full"]["adapter_write_errors"] >= 1 and res["disk_full"]["collection_resumed"], res["disk_full"]
    assert r.returncode == 0, why
