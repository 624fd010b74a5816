"""What a scenario run adds to ``up``'s report: accuracy per time window with the version live in
it, the adaptation rounds, each event's effect, and a PNG of the timeline.

Times are scenario seconds (0 = the start of streaming). A frame's time is its capture time on
the shared frame clock, ``t0 + n / fps - origin``, so a window holds the frames captured in it
whatever their latency. Accuracy uses the stream's labels, for reporting only (no part of the
system sees them).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Callable, Sequence

#: a prediction as the report needs it: (frame, version, pred, label, complete, missing views)
Record = tuple[int, int, int, "int | None", bool, "tuple[int, ...]"]


def frame_time(t0: float, fps: float, origin: float) -> Callable[[int], float]:
    return lambda n: t0 + n / fps - origin


def windows(records: Sequence[Record], t_of: Callable[[int], float], width: float, end: float,
            domain_at: Callable[[float], str] | None = None) -> list[dict[str, Any]]:
    """Accuracy per ``width``-second window over [0, end): frames, labeled, correct, accuracy,
    the versions decoded in it (frames per version) and the one live most, complete frames, the
    views missing per device index, the stream's domain at its middle."""
    n = max(1, int(-(-end // width)))
    acc = [dict(t0=round(i * width, 3), t1=round(min(end, (i + 1) * width), 3), frames=0, labeled=0, correct=0,
                complete=0, versions=Counter(), missing=Counter()) for i in range(n)]
    for f, v, pred, label, complete, missing in records:
        t = t_of(f)
        if not 0 <= t < n * width:
            continue
        w = acc[int(t // width)]
        w["frames"] += 1
        w["versions"][v] += 1
        w["complete"] += int(complete)
        w["missing"].update(missing)
        if label is not None:
            w["labeled"] += 1
            w["correct"] += int(pred == label)
    for w in acc:
        w["accuracy"] = w["correct"] / w["labeled"] if w["labeled"] else None
        w["version"] = w["versions"].most_common(1)[0][0] if w["versions"] else None
        w["versions"] = {str(k): c for k, c in sorted(w["versions"].items())}
        w["missing"] = {str(k): c for k, c in sorted(w["missing"].items())}
        if domain_at is not None:
            w["domain"] = domain_at((w["t0"] + w["t1"]) / 2)
    return acc


def accuracy_between(records: Sequence[Record], t_of, a: float, b: float) -> tuple[float | None, int]:
    lab = [(p, y) for f, _, p, y, _, _ in records if y is not None and a <= t_of(f) < b]
    return (sum(p == y for p, y in lab) / len(lab) if lab else None), len(lab)


def rounds(versions: list[dict], adapter_rollouts: dict, t_of, adapter_rounds: list[dict] | None = None,
           origin: float = 0.0) -> list[dict[str, Any]]:
    """The adaptation rounds: each with its trigger (``initial``, ``channel``, ``domain``: the
    adaptation service's round records, when it keeps them), reason, inputs (target SNRs, step,
    CR, symbols per frame, samples), outcome, when it opened and its version went live (the switch
    frame's time), in scenario seconds. Without round records (an adaptation service that makes one
    round), one entry per version after 0."""
    sw = {}
    for v in versions:
        r = adapter_rollouts.get(v["version"]) or adapter_rollouts.get(str(v["version"])) or {}
        f = v.get("switch_frame") if v.get("switch_frame") is not None else r.get("switch_frame")
        sw[v["version"]] = None if f is None else int(f)
    for v, r in adapter_rollouts.items():
        if int(v) not in sw and r.get("switch_frame") is not None:
            sw[int(v)] = int(r["switch_frame"])
    rel = lambda t: None if t is None else round(float(t) - origin, 3)  # noqa: E731
    out = []
    if adapter_rounds:
        for r in adapter_rounds:
            v, inp = r.get("version"), r.get("inputs") or {}
            f = sw.get(v) if v is not None else None
            ro = adapter_rollouts.get(v) or adapter_rollouts.get(str(v)) or {}
            out.append({"number": r.get("number"), "trigger": r.get("trigger"), "reason": r.get("reason"),
                        "outcome": r.get("outcome"), "version": v, "t_start": rel(r.get("started_at")),
                        "t_training": rel(r.get("training_at")), "t_end": rel(r.get("ended_at")),
                        "switch_frame": f, "t_switch": None if f is None else round(t_of(f), 3),
                        "step": inp.get("step"), "snr_target": inp.get("snr_db"), "cr": inp.get("cr"),
                        "symbols_per_frame": inp.get("symbols_per_frame"), "n_target": inp.get("n_target"),
                        "train_seconds": r.get("train_seconds"), "failed": ro.get("failed") or r.get("error")})
        return out
    for v in sorted(k for k in sw if k > 0):
        r = adapter_rollouts.get(v) or adapter_rollouts.get(str(v)) or {}
        hist = next((x.get("adaptation") for x in versions if x["version"] == v and x.get("adaptation")), None) \
            or r.get("history") or {}
        f = sw[v]
        out.append({"number": None, "trigger": None, "reason": None, "outcome": "committed" if f is not None else None,
                    "version": v, "t_start": None, "t_training": None, "t_end": None, "switch_frame": f,
                    "t_switch": None if f is None else round(t_of(f), 3), "step": None,
                    "snr_target": hist.get("snr_target"), "cr": r.get("cr"), "symbols_per_frame": None,
                    "n_target": hist.get("n_target"), "train_seconds": hist.get("seconds"), "failed": r.get("failed")})
    return out


def round_accuracy(rnds: list[dict], records: Sequence[Record], t_of, width: float, end: float) -> None:
    """Per round (in place): the accuracy in the ``width`` seconds before it opened (or before its
    switch) and in the ``width`` seconds from its switch on (cut at the next switch)."""
    switches = sorted(r["t_switch"] for r in rnds if r.get("t_switch") is not None)
    for r in rnds:
        t0 = r["t_start"] if r.get("t_start") is not None else r.get("t_switch")
        if t0 is not None:
            r["accuracy_before"], r["labeled_before"] = accuracy_between(records, t_of, t0 - width, t0)
        ts = r.get("t_switch")
        if ts is not None:
            nxt = next((x for x in switches if x > ts), end)
            r["accuracy_after"], r["labeled_after"] = accuracy_between(records, t_of, ts, min(ts + width, nxt))


#: the adaptation round each kind of event calls for (adapter/rounds.py's triggers)
EVENT_TRIGGER = {"snr": "channel", "domain": "domain"}


def event_effects(fired: list[dict], rnds: list[dict], records: Sequence[Record], t_of, width: float,
                  end: float) -> list[dict[str, Any]]:
    """For each ``snr`` and ``domain`` event: the accuracy in the ``width`` seconds before it, from
    it until the version switch it led to (the first round live after it with the trigger it calls
    for, :data:`EVENT_TRIGGER`; else the first switch), the seconds until that switch, and the
    accuracy from the switch until the next such event (or the end)."""
    marks = sorted(f["at"] for f in fired if f["kind"] in ("snr", "domain"))
    out = []
    for f in fired:
        if f["kind"] not in ("snr", "domain"):
            continue
        nxt = next((m for m in marks if m > f["at"]), end)
        live = [r for r in rnds if r["t_switch"] is not None and f["at"] <= r["t_switch"] < nxt]
        want = EVENT_TRIGGER[f["kind"]]  # the round this event calls for, when the rounds say their trigger
        sw = next((r for r in live if r.get("trigger") == want), None) or next(
            (r for r in live if r.get("trigger") is None), None) or (live[0] if live else None)
        before, nb = accuracy_between(records, t_of, f["at"] - width, f["at"])
        dip, nd = accuracy_between(records, t_of, f["at"], sw["t_switch"] if sw else nxt)
        e = {"at": f["at"], "kind": f["kind"], "text": f["text"], "accuracy_before": before, "frames_before": nb,
             "accuracy_until_switch": dip, "frames_until_switch": nd,
             "switch_version": sw["version"] if sw else None, "switch_trigger": sw.get("trigger") if sw else None,
             "seconds_to_switch": round(sw["t_switch"] - f["at"], 2) if sw else None}
        if sw:
            e["accuracy_after_switch"], e["frames_after_switch"] = accuracy_between(records, t_of, sw["t_switch"], nxt)
        out.append(e)
    return out


def adapter_changes(samples: list[dict]) -> list[dict[str, Any]]:
    """The adaptation service's (state, version) each time it changed, from the samples."""
    out, last = [], None
    for s in samples:
        cur = (s.get("adapter_state"), s.get("adapter_version"))
        if cur != last and cur[0] is not None:
            out.append({"t": s["t"], "state": cur[0], "version": cur[1], "detail": s.get("adapter_detail")})
        last = cur
    return out


def set_curves(plan, end: float) -> list[list[list[float]]]:
    """Each link's set SNR as breakpoints ``[[t, dB], ...]`` over [0, end]: the plan is linear in
    dB between its schedule's points, so the straight lines between them are exact."""
    sch = plan.snr_schedule()
    out = []
    for k, b in enumerate(plan.base_db):
        pts = [[0.0, float(b)]]
        for t, v in (sch.points.get(k, ()) if sch is not None else ()):
            if t <= end:
                pts.append([float(t), float(v)])
        pts.append([float(end), float(plan.snr_at(end)[k])])
        out.append(pts)
    return out


ROUND_COLOUR = "tab:purple"  # the links take tab10's first colours


def plot_timeline(path: Path, wins: list[dict], samples: list[dict], fired: list[dict], rnds: list[dict],
                  title: str = "", set_db: list[list[list[float]]] | None = None) -> Path:
    """Accuracy per window (the version live in each labeled) and per-link SNR (set: dashed, from
    ``set_db`` breakpoints or else the samples; the server's estimate: solid) over time; scenario
    events (grey, dotted), device outages (red band) and version switches (rounds, purple) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(12.5, 6.8), sharex=True, gridspec_kw={"height_ratios": [1.1, 1]})
    xs = [(w["t0"] + w["t1"]) / 2 for w in wins if w["accuracy"] is not None]
    ys = [100 * w["accuracy"] for w in wins if w["accuracy"] is not None]
    a1.step([w["t0"] for w in wins] + [wins[-1]["t1"]] if wins else [],
            [100 * (w["accuracy"] or 0) for w in wins] + ([100 * (wins[-1]["accuracy"] or 0)] if wins else []),
            where="post", color="tab:blue", alpha=0.35)
    a1.plot(xs, ys, "o-", color="tab:blue", label="accuracy per window")
    last = None
    for w in wins:  # the version live, labeled where it changes
        if w["version"] is not None and w["accuracy"] is not None and w["version"] != last:
            last = w["version"]
            a1.annotate(f"v{w['version']}", ((w["t0"] + w["t1"]) / 2, 100 * w["accuracy"]), textcoords="offset points",
                        xytext=(0, 5), ha="center", fontsize=7, color="tab:blue")
    a1.set_ylabel("accuracy (%)")
    a1.set_ylim(0, 105)
    K = len(samples[0]["snr_set"]) if samples else 0
    cmap = plt.get_cmap("tab10")
    for k in range(K):
        xy = set_db[k] if set_db else [[s["t"], s["snr_set"][k]] for s in samples]
        a2.plot([p[0] for p in xy], [p[1] for p in xy], "--", color=cmap(k % 10), linewidth=1.2,
                label=f"link {k + 1} set")
        est = [(s["t"], s["snr_est"][k]) for s in samples if s.get("snr_est") and k < len(s["snr_est"])
               and s["snr_est"][k] is not None]
        if est:
            a2.plot(*zip(*est), "-", color=cmap(k % 10), linewidth=1.6, label=f"link {k + 1} estimated")
    a2.set_ylabel("SNR (dB)")
    a2.set_xlabel("time from the start of streaming (s)")
    downs = {}
    for f in fired:
        who = (f.get("detail") or {}).get("process")
        if f["kind"] == "device_down":
            downs[who] = f["t"]
        elif f["kind"] == "device_up" and who in downs:
            a1.axvspan(downs.pop(who), f["t"], color="tab:red", alpha=0.08)
    end = wins[-1]["t1"] if wins else None
    for t_down in downs.values():
        if end is not None:
            a1.axvspan(t_down, end, color="tab:red", alpha=0.08)
    for r in rnds:  # a round from its opening to its version going live
        if r.get("t_start") is not None:
            a1.axvspan(r["t_start"], r["t_switch"] if r.get("t_switch") is not None else (r.get("t_end") or r["t_start"]),
                       color=ROUND_COLOUR, alpha=0.10)
    for ax in (a1, a2):
        for f in fired:
            ax.axvline(f["t"], color="0.4", linestyle=":", linewidth=1)
        for r in rnds:
            if r["t_switch"] is not None:
                ax.axvline(r["t_switch"], color=ROUND_COLOUR, linewidth=1.4, alpha=0.8)
        ax.grid(alpha=0.3)
    top = a1.get_ylim()[1]
    for f in fired:
        a1.text(f["t"], top, " " + f["text"], rotation=90, va="top", ha="right", fontsize=7, color="0.3")
    for r in rnds:
        if r["t_switch"] is not None:
            why = f" ({r['trigger']})" if r.get("trigger") else ""
            a1.text(r["t_switch"], 2, f" v{r['version']}{why}", rotation=90, va="bottom", ha="left", fontsize=7,
                    color=ROUND_COLOUR)
    a1.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    a2.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def outages(fired: list[dict], records: Sequence[Record], t_of) -> list[dict[str, Any]]:
    """For each device taken down and brought back: when its views stopped reaching the server
    (the first frame decoded without it after the kill), when they came back (the first frame with
    it after the restart), and how many frames were decoded without it in between."""
    out = []
    downs = [f for f in fired if f["kind"] == "device_down"]
    for d in downs:
        proc = (d.get("detail") or {}).get("process", "")
        try:
            k = int(proc.split("-")[1])
        except (IndexError, ValueError):
            continue
        up = next((f for f in fired if f["kind"] == "device_up" and f["t"] >= d["t"]
                   and (f.get("detail") or {}).get("process") == proc), None)
        after = [(t_of(f), k in missing) for f, _, _, _, _, missing in records if t_of(f) >= d["t"] - 1.0]
        stop = next((t for t, miss in after if miss and t >= d["t"] - 1.0), None)
        back = None if up is None else next((t for t, miss in after if t >= up["t"] and not miss), None)
        hi = back if back is not None else float("inf")
        out.append({"device": k + 1, "index": k, "down_at": d["t"], "up_at": up["t"] if up else None,
                    "views_stopped_at": None if stop is None else round(stop, 2),
                    "views_back_at": None if back is None else round(back, 2),
                    "seconds_back_after_restart": None if back is None or up is None else round(back - up["t"], 2),
                    "frames_without_it": sum(1 for t, miss in after if miss and t < hi)})
    return out
