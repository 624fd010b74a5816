"""The plain-language summary of an ``up`` report: what ``make demo`` ends with.

It says, in a few sentences a newcomer reads at once: what the source model learned, how well the
live system did on the new domain before adaptation, what the adaptation service learned from
(unlabeled frames only) and how well the new version did, and whether the rollout was clean:
the new version live on every party, frames lost, frames decoded across versions.
"""

from __future__ import annotations

from typing import Any


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _pct0(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def adaptation_gain_points(r: dict[str, Any]) -> float | None:
    """Live accuracy of the last version minus version 0's, in percentage points (None: no redeploy)."""
    if r.get("accuracy_before") is None or r.get("accuracy_after") is None:
        return None
    return 100.0 * (r["accuracy_after"] - r["accuracy_before"])


def live_everywhere(r: dict[str, Any]) -> bool:
    """Every device and the server ended on the last version, and it is not version 0."""
    pv = r.get("party_versions") or {}
    final = r["versions"][-1]["version"] if r.get("versions") else 0
    return final > 0 and len(pv) == r["devices"] + 1 and all(v == final for v in pv.values())


def summary_lines(r: dict[str, Any]) -> list[str]:
    K = r["devices"]
    src, tgt = r.get("source_domain") or "the source domain", r.get("target_domain") or "the target domain"
    ls = r.get("link_snr_db") or []
    links = (", ".join(f"{s:g}" for s in ls) if len(ls) <= 8 else
             f"{ls[0]:g} on all {len(ls)}" if len(set(ls)) == 1 else f"{min(ls):g} to {max(ls):g}")
    src_snr = r.get("source_snr_db") or []
    src_snr_s = f"{src_snr[0]:g} dB" if src_snr and len(set(src_snr)) == 1 else ", ".join(f"{s:g}" for s in src_snr)
    sm = r.get("source_model") or {}
    v0 = next((v for v in r.get("versions", []) if v["version"] == 0), None)
    last = r["versions"][-1] if r.get("versions") else None
    lines = []
    if r.get("backbone_weights") == "none":
        lines.append(f"NOTE: random-init {r.get('backbone')} features (no ImageNet weights found): do not expect "
                     "adaptation to show.")
    held = f" ({_pct(sm.get('source_accuracy'))} on held-out {src} images)" if sm.get("source_accuracy") is not None else ""
    lines.append(f"1. A source model ({r.get('backbone')}) learned the classes from labeled '{src}' images at "
                 f"{src_snr_s}{held}.")
    who = (f"{K} replayed devices ({r['device_processes']} processes)" if r.get("replay") else
           f"{K} camera processes")
    sc = r.get("scenario")
    if sc:  # the stream and the links change over the run: the windows below say how it went
        doms = [d["domain"] for d in (sc.get("link_plan") or {}).get("domains", [])] or [tgt]
        lines.append(f"2. {who} streamed '{doms[0]}'" + "".join(f", then '{d}'" for d in doms[1:])
                     + f" over links at {links} dB at first, on the timeline of scenario {sc['name']} (below).")
        lines.append(f"3. {len(r.get('rounds') or [])} adaptation round(s), each from unlabeled frames only (below); "
                     f"version {last['version'] if last else 0} was live at the end.")
    else:
        lines.append(f"2. {who} streamed '{tgt}', a domain it was not trained on, over noisier links "
                     f"({links} dB): {_pct(r.get('accuracy_before'))} correct before adaptation "
                     f"(version 0, {v0['frames'] if v0 else 0} frames).")
    gain = None if sc else adaptation_gain_points(r)
    if sc:
        pass  # its rounds and windows follow
    elif gain is None:
        lines.append(f"3. No new version was rolled out during the run (adaptation needs {r.get('adapt_after')} "
                     f"unlabeled frames; {r.get('target_samples') or 0} collected): see {r.get('report_path')} "
                     "and the adapter log.")
    else:
        lines.append(f"3. The adaptation service learned from {r.get('target_samples') or r.get('adapt_after')} "
                     f"unlabeled '{tgt}' frames (no labels) and rolled version {last['version']} out live: "
                     f"{_pct(r.get('accuracy_after'))} correct after adaptation ({last['frames']} frames), "
                     f"{gain:+.1f} points.")
    rd = r.get("redeploy_seconds")
    where = ("live on every party (" + f"{K} devices and the server)" if live_everywhere(r)
             else "NOT live on every party: " + ", ".join(f"{p} v{v}" for p, v in (r.get("party_versions") or {}).items()))
    if gain is not None:
        lines.append(f"4. Version {last['version']} is {where}"
                     + (f", {rd:.2f} s after training ended" if rd is not None else "") + "; "
                     f"frames lost: {r['frames_lost']}, frames mixing versions: {r['mismatched_version_frames']}, "
                     f"rejected messages: {r['rejected_messages']['total']}.")
    else:
        lines.append(f"4. Frames lost: {r['frames_lost']}, frames mixing versions: {r['mismatched_version_frames']}.")
    for ro in r.get("rollouts") or []:
        if ro.get("failed"):
            f = ro["failed"]
            lines.append(f"WARNING: the rollout of version {ro['version']} failed ({f.get('reason')}; unacknowledged: "
                         f"{', '.join(f.get('unacknowledged') or []) or '-'}): nothing was committed, every party "
                         "stayed on its version.")
        elif ro.get("unconfirmed"):
            lines.append(f"WARNING: version {ro['version']} was committed but never confirmed by "
                         f"{', '.join(ro['unconfirmed'])}: they switch when the commit reaches them.")
    if r.get("scenario"):
        lines += scenario_lines(r["scenario"])
    elif len(r.get("rounds") or []) > 1:
        lines += round_lines(r["rounds"])
    if r.get("wall_seconds") is not None:
        m, s = divmod(int(round(r["wall_seconds"])), 60)
        lines.append(f"Whole run: {m} min {s:02d} s (source training included). Report: {r.get('report_path')}")
    if (r.get("scenario") or {}).get("png"):
        lines.append(f"Timeline plot: {r['scenario']['png']}")
    return lines


def round_lines(rounds: list[dict[str, Any]]) -> list[str]:
    """One line per adaptation round: trigger, step, target SNRs, when live, accuracy around it."""
    out = []
    for r in rounds:
        when = "never live" if r.get("t_switch") is None else f"live at {r['t_switch']:.0f} s"
        opened = f"opened at {r['t_start']:.0f} s, " if r.get("t_start") is not None else ""
        what = ", ".join(x for x in (r.get("trigger"), r.get("step") and f"step {r['step']}",
                                     r.get("cr") and f"CR {r['cr']:g}") if x)
        snr = f", target SNR {' '.join(f'{v:g}' for v in r['snr_target'])} dB" if r.get("snr_target") else ""
        acc = (f": {_pct(r.get('accuracy_before'))} before, {_pct(r.get('accuracy_after'))} after"
               if "accuracy_before" in r or "accuracy_after" in r else "")
        bad = f" ({r.get('outcome')})" if r.get("outcome") not in (None, "committed") else ""
        out.append(f"  round{' ' + str(r['number']) if r.get('number') else ''} ({what or 'adaptation'}{snr}): "
                   f"{opened}version {r.get('version')} {when}{acc}{bad}" + (" FAILED" if r.get("failed") else ""))
    return out


def scenario_lines(sc: dict[str, Any]) -> list[str]:
    """The scenario's timeline in a few lines: events, rounds, accuracy per window, outages."""
    lines = [f"Scenario {sc['name']}: " + "; ".join(f"{e['t']:.0f} s {e['text']}" for e in sc.get("events", []))
             + (f" (not reached: {', '.join(sc['not_fired'])})" if sc.get("not_fired") else "")]
    lines += round_lines(sc.get("rounds", []))
    w = sc.get("windows") or []
    if w:
        lines.append(f"  accuracy per {sc['window_s']:g} s window from t (version live): " + " ".join(
            f"{x['t0']:.0f}s:{_pct0(x['accuracy'])}(v{'-' if x['version'] is None else x['version']})" for x in w))
    for e in sc.get("event_effects", []):
        sw = (f"; version {e['switch_version']} live {e['seconds_to_switch']:.0f} s later: "
              f"{_pct(e.get('accuracy_after_switch'))}") if e.get("switch_version") is not None else "; no new version after it"
        lines.append(f"  {e['text']} at {e['at']:.0f} s: {_pct(e['accuracy_before'])} before, "
                     f"{_pct(e['accuracy_until_switch'])} until the next round{sw}")
    for o in sc.get("device_outages", []):
        lines.append(f"  device {o['device']} down at {o['down_at']:.0f} s: its views stopped at "
                     f"{o['views_stopped_at'] if o['views_stopped_at'] is not None else '-'} s, back at "
                     f"{o['views_back_at'] if o['views_back_at'] is not None else '-'} s "
                     f"({o['frames_without_it']} frames decoded without it)")
    return lines
