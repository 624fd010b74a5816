"""How well each domain-drift statistic tells a new domain from the old one (issue 11), offline.

    python bench/drift_power.py --data PACS --checkpoint runs/scenario-drift/source \\
        --reference art_painting --shifted cartoon --snr 5,-15,5,5 --windows 20 --out runs/bench/drift-power.json

On a checkpoint's cached backbone features (no label is read), random windows of the reference
domain against (a) disjoint windows of the same domain (the null) and (b) windows of the shifted
domain. Two families of statistics:

* the server's, on the *received* features ``z_hat`` at ``--snr`` (the source model's compressors
  and link): the MMD over all links together, and the largest per-link MMD
  (:class:`edge_emulator.server.health.HealthMonitor`), each standardised by the split-half null
  of its reference window;
* the adaptation service's feature test (:class:`edge_emulator.adapter.drift.FeatureMonitor`) on
  the cameras' backbone features: reference = ``--train-samples`` samples (what a version learned
  from), live = the newest 64; its permutation p-value.

* false alarms on a stream of the reference domain alone (``--null-streams`` streams of
  ``--stream-seconds`` s at 4 frames/s): one feature test a second of the newest 64 frames against
  656 earlier samples, as the service runs it, and when the hold rule (10 s) would have fired,
  without a debounce (the service's rule) and with a 5 s one.

Prints a table and writes JSON. The scores of the prediction signals are printed too (mean
confidence on each domain), since a detector that reads only them misses a shift the model is
confident about.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_emulator.adapter.drift import FeatureMonitor  # noqa: E402
from edge_emulator.checkpoint import load_checkpoint  # noqa: E402
from edge_emulator.config import parse_snr  # noqa: E402
from edge_emulator.pipeline import Extractor, domain_features, open_dataset  # noqa: E402
from edge_emulator.server.health import HealthMonitor  # noqa: E402
from edge_emulator.twosample import median_bandwidth, mmd2_unbiased  # noqa: E402


def received(system, x: torch.Tensor, snr: list[float], seed: int) -> tuple[np.ndarray, np.ndarray]:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        logits, z = system.forward_features(x, True, g, snr_db=snr)
    return z.reshape(len(x), -1).numpy().astype(np.float64), torch.softmax(logits, 1).max(1).values.numpy()


def joint_z(ref: np.ndarray, live: np.ndarray, rng: np.random.Generator) -> float:
    bw = median_bandwidth(ref)
    half = len(ref) // 2
    nulls = []
    for _ in range(16):
        i = rng.permutation(len(ref))
        nulls.append(mmd2_unbiased(ref[i[:half]], ref[i[half:2 * half]], bw))
    return (mmd2_unbiased(live, ref, bw) - np.mean(nulls)) / max(np.std(nulls), 1e-12)


def per_link_z(ref: np.ndarray, live: np.ndarray, K: int, window: int) -> float:
    h = HealthMonitor(window=window, num_links=K)
    p = np.full((window, 2), 0.5)
    h.add(1, p, ref)
    h.add(1, p, live)
    return float(h.snapshot()["mmd_z"])


def null_streams(x: np.ndarray, n: int, seconds: int, w: int, rng: np.random.Generator, fps: int = 4,
                 n_ref: int = 656, alpha: float = 0.01, hold_s: float = 10.0) -> dict:
    """When the feature test's hold rule fires on streams of one domain (module docstring)."""
    from edge_emulator.adapter.drift import DriftState, HoldDetector

    fired: dict[str, list] = {"0 s": [], "5 s": []}
    below = []
    for s in range(n):
        order = rng.permutation(len(x))
        mon = FeatureMonitor(window=w, seed=s)
        mon.set_reference(x[order[:n_ref]])
        stream = x[order[n_ref:]]
        ps = [mon.test(stream[end - w:end])["p"] for end in range(w, min(len(stream), w + fps * seconds), fps)]
        below += [p < alpha for p in ps]
        for rel, name in ((0.0, "0 s"), (5.0, "5 s")):
            h, at = HoldDetector(hold_s, rel), None
            for t, p in enumerate(ps):
                if h.update(p < alpha, float(t)) is DriftState.DRIFTED:
                    at = t
                    break
            fired[name].append(at)
    return {"streams": n, "seconds": seconds, "alpha": alpha, "hold_s": hold_s, "fired_at_s": fired,
            "share_below_alpha": float(np.mean(below)) if below else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--reference", default="art_painting")
    ap.add_argument("--shifted", default="cartoon")
    ap.add_argument("--snr", default="5,-15,5,5")
    ap.add_argument("--window", type=int, default=64)
    ap.add_argument("--train-samples", default="80,320,1024")
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--null-streams", type=int, default=6)
    ap.add_argument("--stream-seconds", type=int, default=340)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    system, meta = load_checkpoint(a.checkpoint, with_extractor=True)
    K = system.cfg.num_devices
    snr = parse_snr(a.snr, K)
    folder = open_dataset(a.data)
    ex = Extractor(system.extractor, system.cfg.backbone, system.cfg.weights, meta.get("weights_identity", ""))
    fs = domain_features(folder, [a.reference, a.shifted], ex, system.cfg, show_progress=False)
    system.extractor = None
    system.eval()
    (za, ca), (zc, cc) = (received(system, fs[d].x, snr, a.seed) for d in (a.reference, a.shifted))
    fa, fc = (fs[d].x.numpy().astype(np.float64) for d in (a.reference, a.shifted))
    rng = np.random.default_rng(a.seed)
    w = a.window
    rows = []

    def summarise(name, null, alt, rule):
        null, alt = np.asarray(null), np.asarray(alt)
        rows.append({"statistic": name, "rule": rule, "null_mean": float(null.mean()), "null_max": float(null.max()),
                     "shifted_mean": float(alt.mean()), "shifted_min": float(alt.min())})

    nj, aj, nl, al = [], [], [], []
    for _ in range(a.windows):
        p, q = rng.permutation(len(za)), rng.permutation(len(zc))[:w]
        ref, live = za[p[:w]], za[p[w:2 * w]]
        nj.append(joint_z(ref, live, rng))
        aj.append(joint_z(ref, zc[q], rng))
        nl.append(per_link_z(ref, live, K, w))
        al.append(per_link_z(ref, zc[q], K, w))
    summarise(f"received z_hat at {a.snr} dB, all links in one kernel (z)", nj, aj, "z > 4")
    summarise(f"received z_hat at {a.snr} dB, largest per-link (z)", nl, al, "z > 4")
    for n in (int(v) for v in a.train_samples.split(",")):
        npv, apv = [], []
        for _ in range(a.windows):
            mon = FeatureMonitor(window=w, seed=int(rng.integers(1 << 30)))
            p = rng.permutation(len(fa))
            mon.set_reference(fa[p[:n]])
            npv.append(mon.test(fa[p[n:n + w]])["p"])
            apv.append(mon.test(fc[rng.permutation(len(fc))[:w]])["p"])
        rows.append({"statistic": f"backbone features, {n} training samples (p-value)", "rule": "p < 0.01",
                     "null_min_p": float(min(npv)), "null_share_beyond": float(np.mean(np.array(npv) < 0.01)),
                     "shifted_max_p": float(max(apv)), "shifted_share_beyond": float(np.mean(np.array(apv) < 0.01))})
    alarms = null_streams(fa, a.null_streams, a.stream_seconds, w, rng)
    out = {"false_alarms": alarms, "reference": a.reference, "shifted": a.shifted, "snr_db": snr, "window": w, "windows": a.windows,
           "confidence": {a.reference: float(ca.mean()), a.shifted: float(cc.mean())}, "rows": rows,
           "command": " ".join(["python", "bench/drift_power.py", *sys.argv[1:]])}
    print(f"mean confidence: {a.reference} {ca.mean():.3f}, {a.shifted} {cc.mean():.3f}")
    for r in rows:
        if "null_max" in r:
            print(f"{r['statistic']:62s} null mean {r['null_mean']:6.2f} max {r['null_max']:6.2f} | "
                  f"shifted mean {r['shifted_mean']:7.2f} min {r['shifted_min']:7.2f}  ({r['rule']})")
        else:
            print(f"{r['statistic']:62s} null: min p {r['null_min_p']:.3f}, beyond {100 * r['null_share_beyond']:.0f} % | "
                  f"shifted: max p {r['shifted_max_p']:.3f}, beyond {100 * r['shifted_share_beyond']:.0f} %")
    for rel, fired in alarms["fired_at_s"].items():
        print(f"null streams ({a.null_streams} x {a.stream_seconds} s of {a.reference}), hold 10 s, debounce {rel}: "
              f"fired in {sum(f is not None for f in fired)} (at {fired}); share of tests p < 0.01: "
              f"{alarms['share_below_alpha']:.3f}")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
