"""`edge-emu experiment table`: the paper's Tables III-V on PACS.

All 12 transfer tasks, CR 0.1, all links at 5 dB (no channel change), Test-d, SC-DA (when the
method is registered), DANN and DASEIN-S1, mean ± std over seeds, analog and digital (q_b = 2)
links, with the average row. Test-d's model does not depend on the target, so it is trained once
per (source, seed, channel) and evaluated on the three targets.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..adapt import METHODS, AdaptConfig
from ..config import write_json
from ..metrics import confusion_matrix, plot_confusion
from ..progress import progress_bar
from .common import (PACS_DOMAINS, ResultStore, accuracy_at, command_line, fit, fmt_pm, load_domains, log_line,
                     machine_info, mean_std, received_features, split, system_config, thin_history)

TABLE_METHODS = ("test-d", "sc-da", "dann", "dasein-s1")


def parse_tasks(tasks: Sequence[str] | None, domains: Sequence[str]) -> list[tuple[str, str]]:
    from ..config import ConfigError

    if not tasks:
        return [(s, t) for s in domains for t in domains if s != t]
    out = []
    for spec in tasks:
        for item in str(spec).split(","):
            item = item.strip()
            if not item:
                continue
            sep = "->" if "->" in item else (":" if ":" in item else None)
            if sep is None:
                raise ConfigError(f"task {item!r} must look like SOURCE->TARGET (e.g. photo->art_painting)")
            s, t = (p.strip() for p in item.split(sep, 1))
            for d in (s, t):
                if d not in domains:
                    raise ConfigError(f"unknown domain {d!r} in task {item!r}; available: {', '.join(domains)}")
            if s == t:
                raise ConfigError(f"task {item!r} has the same source and target")
            out.append((s, t))
    return out


def run_table(*, data: str | None, out: Path, seeds: int = 3, tasks: Sequence[str] | None = None,
              epochs: int = 100, channels: Sequence[str] = ("analog", "digital"), methods: Sequence[str] | None = None,
              cr: float = 0.1, snr: float = 5.0, bits: int = 2, backbone: str = "mobilenet_v2",
              weights: str = "imagenet", cache_dir: Path | None = None, max_per_class: int | None = None,
              eval_every: int = 5, plot_task: str = "photo->art_painting", device: str = "cpu",
              show_progress: bool | None = None, report_only: bool = False) -> dict:
    """Run (or, with ``report_only``, only summarise) the table; returns the summary written to table.json."""
    from ..config import ConfigError
    from ..pipeline import configure_torch

    configure_torch()
    out = Path(out)
    store = ResultStore(out)
    methods = [m for m in (methods or TABLE_METHODS)]
    for m in methods:
        if m not in TABLE_METHODS:
            raise ConfigError(f"the table compares {', '.join(TABLE_METHODS)}; got {m!r}")
    for c in channels:
        if c not in ("analog", "digital"):
            raise ConfigError(f"unknown channel {c!r}; choose analog or digital")
    if seeds < 1 or epochs < 1:
        raise ConfigError("--seeds and --epochs must be >= 1")
    from ..pipeline import open_dataset

    domains = list(open_dataset(data).domains)
    task_list = parse_tasks(tasks, domains)
    needed = sorted({d for st in task_list for d in st}, key=domains.index)
    folder, sets, weights_id = load_domains(data, needed, backbone=backbone, weights=weights, cache_dir=cache_dir,
                                            max_per_class=max_per_class, device=device, show_progress=show_progress)
    extractor = getattr(load_domains, "last_extractor", None)
    classes = list(folder.classes)
    sources = list(dict.fromkeys(s for s, _ in task_list))
    run_methods = [m for m in methods if m == "test-d" or m in METHODS]
    missing = [m for m in methods if m not in run_methods]
    plot_src, plot_tgt = plot_task.split("->") if "->" in plot_task else (None, None)
    n_units = seeds * len(channels) * (len(sources) * ("test-d" in run_methods)
                                       + len(task_list) * len([m for m in run_methods if m != "test-d"]))
    t_start = time.perf_counter()
    done = 0
    with progress_bar("table", n_units, show_progress) as bar:
        for s in range(seeds):
            for ch in channels:
                cfg0 = AdaptConfig(epochs=epochs, seed=s, device=device, eval_every=eval_every, snr_target=[snr] * 4)
                sys_cfg = system_config(classes, backbone=backbone, weights=weights, cr=cr, channel=ch, bits=bits,
                                        snr_db=snr)
                for src in sources:
                    train, val = split(sets[src], s)
                    tgts = [t for (a, t) in task_list if a == src]
                    if "test-d" in run_methods:
                        key = f"{ch}/{src}/test-d/seed{s}"
                        rec = store.get(key)
                        todo = [t for t in tgts if rec is None or t not in rec.get("targets", {})]
                        if todo and not report_only:
                            # the source model does not depend on the target: trained once, saved, and
                            # evaluated on every target asked for (now or by a later, wider run)
                            system = store.load_model(key) if rec is not None else None
                            if system is None:
                                system, hist, secs = fit("test-d", sys_cfg, train, sets[tgts[0]], copy.deepcopy(cfg0),
                                                         curves_target=sets[tgts[0]], curve_snr=[snr] * 4)
                                store.save_model(key, system)
                                old = rec or {}
                                rec = {"channel": ch, "source": src, "method": "test-d", "seed": s, "seconds": secs,
                                       "source_accuracy": accuracy_at(system, val, snr, s)[0],
                                       "targets": dict(old.get("targets", {})),
                                       "history": thin_history(hist["epochs"]), "curve_target": tgts[0]}
                            for t in todo:
                                acc, pred = accuracy_at(system, sets[t], snr, s)
                                rec["targets"][t] = {"target_accuracy": acc, "confusion_matrix":
                                                     confusion_matrix(pred, sets[t].y, len(classes)).tolist()}
                            store.put(key, {k: v for k, v in rec.items() if k != "key"})
                            log_line(out, f"{key}: " + ", ".join(f"{t} {100 * v['target_accuracy']:.1f}"
                                                                 for t, v in rec["targets"].items()) +
                                     f" ({rec['seconds']:.0f} s)")
                        done += 1
                        bar(done, info=key)
                    for t in tgts:
                        for m in run_methods:
                            if m == "test-d":
                                continue
                            key = f"{ch}/{src}->{t}/{m}/seed{s}"
                            if store.get(key) is None and not report_only:
                                ctx = {"folder": folder, "source_domain": src, "target_domain": t,
                                       "max_per_class": max_per_class, "cache_dir": cache_dir,
                                       "extractor": extractor, "out": out / "scda" / f"{ch}-{src}-{t}-seed{s}"}
                                system, hist, secs = fit(m, sys_cfg, train, sets[t], copy.deepcopy(cfg0),
                                                         curves_target=sets[t], curve_snr=[snr] * 4, context=ctx)
                                logits = hist.pop("target_logits", None)
                                acc, pred = accuracy_at(system, sets[t], snr, s, logits=logits)
                                res = {"channel": ch, "source": src, "target": t, "method": m, "seed": s,
                                       "seconds": secs, "target_accuracy": acc,
                                       "source_accuracy": accuracy_at(system, val, snr, s)[0],
                                       "confusion_matrix": confusion_matrix(pred, sets[t].y, len(classes)).tolist(),
                                       "history": thin_history(hist.get("epochs", []))}
                                if s == 0 and (src, t) == (plot_src, plot_tgt) and m != "sc-da":
                                    store.save_model(key, system)
                                store.put(key, res)
                                log_line(out, f"{key}: {100 * acc:.1f} % ({secs:.0f} s)")
                            done += 1
                            bar(done, info=key)
    summary = summarize_table(out, classes=classes, channels=channels, tasks=task_list, methods=methods,
                              missing=missing, sets=sets, plot_task=(plot_src, plot_tgt), snr=snr,
                              settings={"cr": cr, "snr_db": snr, "bits": bits, "epochs": epochs, "seeds": seeds,
                                        "backbone": backbone, "weights": weights_id, "batch_size": 16,
                                        "data": str(folder.root), "eval_every": eval_every})
    summary["wall_seconds_this_run"] = time.perf_counter() - t_start
    write_json(out / "table.json", summary)
    return summary


def _cell(store: ResultStore, ch: str, s: str, t: str, m: str, seeds: int) -> list[float]:
    vals = []
    for k in range(seeds):
        if m == "test-d":
            r = store.get(f"{ch}/{s}/test-d/seed{k}")
            if r and t in r.get("targets", {}):
                vals.append(r["targets"][t]["target_accuracy"])
        else:
            r = store.get(f"{ch}/{s}->{t}/{m}/seed{k}")
            if r:
                vals.append(r["target_accuracy"])
    return vals


def summarize_table(out: Path, *, classes, channels, tasks, methods, missing, sets, plot_task, snr, settings) -> dict:
    store = ResultStore(out)
    seeds = int(settings["seeds"])
    summary: dict = {"experiment": "table", "command": command_line(), "machine": machine_info(),
                     "settings": settings, "not_available": missing, "channels": {}}
    md = [f"# PACS: target accuracy (%) at CR {settings['cr']}, all links {snr:g} dB "
          f"({settings['backbone']} frozen features, E = {settings['epochs']}, last epoch, mean ± std over seeds)", ""]
    md.append(f"Command: `{summary['command']}`  ")
    m = summary["machine"]
    md.append(f"Machine: {m['cpu']} ({m['cores']} cores, {m.get('threads', '?')} torch thread(s)), GPU: {'yes' if m['gpu'] else 'no'}, torch {m['torch']}")
    if missing:
        md.append(f"\nNot available in this build: {', '.join(missing)} (shown as n/a).")
    for ch in channels:
        rows, per_method_means = [], {mm: [] for mm in methods}
        for (s, t) in tasks:
            row = {"task": f"{s}->{t}"}
            for mm in methods:
                vals = _cell(store, ch, s, t, mm, seeds)
                row[mm] = {"mean": mean_std(vals)[0] if vals else None, "std": mean_std(vals)[1] if vals else None,
                           "n": len(vals), "values": vals}
                if vals:
                    per_method_means[mm].append(mean_std(vals)[0])
            rows.append(row)
        complete = {mm: len(per_method_means[mm]) == len(tasks) for mm in methods}
        avg = {mm: (float(np.mean(v)) if v else None) for mm, v in per_method_means.items()}
        summary["channels"][ch] = {"rows": rows, "average": avg, "average_complete": complete}
        title = "analog (AWGN)" if ch == "analog" else f"digital (q_b = {settings['bits']}, QPSK)"
        md += ["", f"## {title}", "", "| Task | " + " | ".join(_name(mm) for mm in methods) + " |",
               "|---|" + "---|" * len(methods)]
        for row in rows:
            cells = []
            for mm in methods:
                c = row[mm]
                cells.append("n/a" if not c["n"] else (fmt_pm(c["values"]) + ("" if c["n"] == seeds else f" ({c['n']}/{seeds} seeds)")))
            md.append(f"| {row['task'].replace('->', '→')} | " + " | ".join(cells) + " |")
        md.append("| **Avg** | " + " | ".join(
            ("n/a" if avg[mm] is None else f"**{100 * avg[mm]:.2f}**" + ("" if complete[mm] else f" ({len(per_method_means[mm])}/{len(tasks)} tasks)"))
            for mm in methods) + " |")
    (out / "table.md").write_text("\n".join(md) + "\n")
    _table_plots(out, store, classes, channels, plot_task, sets, snr, summary)
    return summary


def _name(m: str) -> str:
    return {"test-d": "Test-d", "sc-da": "SC-DA", "dann": "DANN", "dasein-s1": "DASEIN-S1"}.get(m, m)


def _table_plots(out: Path, store: ResultStore, classes, channels, plot_task, sets, snr, summary) -> None:
    from .plots import plot_curves, plot_lines, plot_tsne
    from .tsne import tsne

    src, tgt = plot_task
    pngs = []
    # per-task bars as lines (one panel per channel)
    panels = {}
    for ch in channels:
        rows = summary["channels"][ch]["rows"]
        series = {}
        for mm in ("test-d", "sc-da", "dann", "dasein-s1"):
            xs, ys, es = [], [], []
            for i, r in enumerate(rows):
                c = r.get(mm)
                if c and c["n"]:
                    xs.append(i), ys.append(100 * c["mean"]), es.append(100 * c["std"])
            if xs:
                series[mm] = (xs, ys, es)
        panels[ch] = series
    if any(panels.values()):
        p = out / "table-tasks.png"
        plot_lines(panels, p, xlabel="task index (order of table.md)", title="PACS, CR 0.1, 5 dB")
        pngs.append(p.name)
    if src is None:
        summary["plots"] = pngs
        return
    for ch in channels:
        for mm in ("test-d", "dasein-s1", "dann"):
            r = store.get(f"{ch}/{src}/test-d/seed0") if mm == "test-d" else store.get(f"{ch}/{src}->{tgt}/{mm}/seed0")
            if not r:
                continue
            cm = np.asarray(r["targets"][tgt]["confusion_matrix"] if mm == "test-d" else r["confusion_matrix"])
            acc = np.trace(cm) / max(cm.sum(), 1)
            p = out / f"confusion-{ch}-{mm}-{src}-{tgt}.png"
            plot_confusion(cm, classes, p, title=f"{_name(mm)} {src}→{tgt} ({ch}): {acc:.1%}")
            pngs.append(p.name)
        hists = {}
        for mm in ("test-d", "dann", "dasein-s1"):
            r = store.get(f"{ch}/{src}/test-d/seed0") if mm == "test-d" else store.get(f"{ch}/{src}->{tgt}/{mm}/seed0")
            if r and (mm != "test-d" or r.get("curve_target") == tgt):
                hists[mm] = r["history"]
        if hists:
            p = out / f"curves-{ch}-{src}-{tgt}.png"
            plot_curves(hists, p, title=f"{src}→{tgt}, {ch}, seed 0 (target accuracy every few epochs, reporting only)")
            pngs.append(p.name)
        emb = {}
        for mm, key in (("test-d", f"{ch}/{src}/test-d/seed0"), ("dasein-s1", f"{ch}/{src}->{tgt}/dasein-s1/seed0")):
            system = store.load_model(key)
            if system is None or tgt not in sets:
                continue
            z, y = received_features(system, sets[tgt], snr, seed=0)
            emb[f"{_name(mm)} (before adaptation)" if mm == "test-d" else f"{_name(mm)} (after)"] = (tsne(z, seed=0), y)
        if emb:
            p = out / f"tsne-{ch}-{src}-{tgt}.png"
            plot_tsne(emb, classes, p, title=f"t-SNE of received target features z_hat, {src}→{tgt} ({ch})")
            pngs.append(p.name)
    summary["plots"] = pngs
