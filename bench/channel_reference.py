"""The offline reference of a live channel round: DASEIN step 2 from that round's own teacher (issue 11).

    python bench/channel_reference.py --data PACS --checkpoint runs/scenario-drift/source \\
        --state-dir runs/scenario-drift7/up/adapter-state --target art_painting --seeds 3

A run's adapter state keeps each version's teacher (``models/teacher-v<N>.pt``) and its rounds
(``state.json``). For the first committed channel round this runs ``kd_system`` offline from the
same teacher, at the round's SNRs, on the whole target domain's cached backbone features (what
an offline user of step 2 would run), once per seed, service settings (batch 16), and reports
its accuracy there (3 noise draws) and the teacher's at the source SNR. The labels are read for
this report only. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import cached_domains  # noqa: E402
from edge_emulator.adapt.job import accuracy_draws  # noqa: E402
from edge_emulator.adapter.dasein import kd_system  # noqa: E402
from edge_emulator.config import SERVICE_BATCH_SIZE, SystemConfig  # noqa: E402
from edge_emulator.models import EdgeInferenceSystem  # noqa: E402


def teachers_of(state_dir: Path, version: int) -> list[EdgeInferenceSystem]:
    d = torch.load(state_dir / "models" / f"teacher-v{version}.pt", map_location="cpu", weights_only=True)
    cfg = SystemConfig.from_dict(json.loads(d["cfg"]))
    out = []
    for state in d.get("states") or [d["state"]]:
        t = EdgeInferenceSystem(cfg)
        t.load_state_dict(state, strict=False)
        out.append(t.eval())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--state-dir", required=True, type=Path)
    ap.add_argument("--source", default="photo")
    ap.add_argument("--target", default="art_painting")
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(2)
    state = json.loads((a.state_dir / "state.json").read_text())
    rounds = [r for r in state["rounds"] if r["trigger"] == "channel" and r["outcome"] == "committed"]
    if not rounds:
        raise SystemExit(f"{a.state_dir}: no committed channel round")
    v, snr = rounds[0]["version"], rounds[0]["inputs"]["snr_db"]
    _, fs = cached_domains(a.checkpoint, a.data, [a.source, a.target])
    src, tgt = fs[a.source], fs[a.target]
    teachers = teachers_of(a.state_dir, v)
    accs = []
    for seed in range(a.seeds):
        kd, _ = kd_system(teachers, src, tgt.x, snr_target=snr, batch_size=SERVICE_BATCH_SIZE, seed=seed)
        accs.append(100 * accuracy_draws(kd, tgt, snr, 0, 3)[0])
    t_acc = [100 * accuracy_draws(t, tgt, t.cfg.snr_db, 0, 3)[0] for t in teachers]
    print(json.dumps({"state_dir": str(a.state_dir), "round": rounds[0]["number"], "version": v, "snr_db": snr,
                      "teachers": len(teachers), "teacher_accuracy_at_source_snr": [round(x, 2) for x in t_acc],
                      "offline_step2": [round(x, 2) for x in accs], "mean": round(float(np.mean(accs)), 2),
                      "std": round(float(np.std(accs, ddof=1)), 2) if len(accs) > 1 else None}, indent=1))


if __name__ == "__main__":
    main()
