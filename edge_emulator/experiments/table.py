"""`edge-emu experiment table`: the paper's Tables III-V on PACS, with the label-free selection.

All 12 transfer tasks, CR 0.1, all links at 5 dB, mean ± std over seeds, analog and digital
(q_b = 2, QPSK) links, with the average row. Columns:

| column | run |
|---|---|
| ``test-d`` | source training only (paper preset: Table II), deployed as is |
| ``dann`` | DANN with the paper preset's schedule |
| ``dasein-s1-paper`` | DASEIN step 1, ``--preset paper`` |
| ``test-d-dsan`` | source training only with the dsan preset's schedule (the grid's lambda 0 candidate) |
| ``dasein-s1-dsan`` | DASEIN step 1, ``--preset dsan`` |
| ``dasein-s1-auto`` | DASEIN step 1 chosen by ``--select`` (validator ``im``) from ``--grid`` over the dsan preset |
| ``dasein`` | full DASEIN: the auto-selected step 1, then step 2 (KD) at the target SNR |
| ``sc-da`` | the GAN baseline (slow: only on the tasks ``--scda-tasks`` names) |

Each (channel, task) trains three jobs, every one stacking its seeds and candidates in one pass:
``paper`` (lambda 0 = Test-d and lambda 0.1 = DASEIN-S1 of the paper preset), ``dann``, and ``auto``
(the grid, the selection and step 2; the grid holds the dsan preset's lambda 0.5, so its
candidate is the dsan column). A job's result is saved under ``OUT/results/`` when it ends, and
a rerun skips it (resumable).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..adapt import AdaptConfig, AdaptJob, report, run_job
from ..adapt.select import parse_grid
from ..config import ConfigError, write_json
from ..metrics import plot_confusion
from ..progress import progress_bar
from .common import (ResultStore, command_line, fmt_pm, load_domains, log_line, machine_info, mean_std,
                     received_features, system_config, thin_history)

COLUMNS = ("test-d", "dann", "dasein-s1-paper", "test-d-dsan", "dasein-s1-dsan", "dasein-s1-auto", "dasein", "sc-da")
NAMES = {"test-d": "Test-d", "dann": "DANN", "test-d-dsan": "Test-d (dsan schedule)", "dasein-s1-paper": "DASEIN-S1 (paper)",
         "dasein-s1-dsan": "DASEIN-S1 (dsan)", "dasein-s1-auto": "DASEIN-S1 (auto)", "dasein": "DASEIN",
         "sc-da": "SC-DA"}
UNIT_OF = {"test-d": "paper", "dasein-s1-paper": "paper", "dann": "dann", "test-d-dsan": "auto", "dasein-s1-dsan": "auto",
           "dasein-s1-auto": "auto", "dasein": "auto", "sc-da": "sc-da"}
TABLE_GRID = "lambda_uda=0,0.1,0.5,1"


def parse_tasks(tasks: Sequence[str] | None, domains: Sequence[str]) -> list[tuple[str, str]]:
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


def _job(unit: str, sys_cfg, seeds: int, device: str, grid: str, validator: str, overrides: dict) -> AdaptJob:
    if unit == "paper":
        cfg = AdaptConfig.from_preset("paper", device=device, **overrides)
        return AdaptJob("dasein-s1", sys_cfg, cfg, seeds=seeds, grid={"lambda_uda": [0.0, cfg.lambda_uda]})
    if unit == "dann":
        return AdaptJob("dann", sys_cfg, AdaptConfig.from_preset("paper", device=device, **overrides), seeds=seeds)
    if unit == "sc-da":
        return AdaptJob("sc-da", sys_cfg, AdaptConfig.from_preset("paper", device=device, **overrides), seeds=seeds)
    cfg = AdaptConfig.from_preset("dsan", device=device, **overrides)
    g = parse_grid(grid)
    if cfg.lambda_uda not in g.get("lambda_uda", [cfg.lambda_uda]):
        g["lambda_uda"] = sorted(set(g["lambda_uda"]) | {cfg.lambda_uda})
    return AdaptJob("dasein", sys_cfg, cfg, seeds=seeds, grid=g, select=validator)


def _rows(result, src_fs, tgt_fs) -> list[dict]:
    rows = report(result, src_fs, tgt_fs)
    for r in rows:
        r["history"] = thin_history(r["history"])
    return rows


@dataclass(frozen=True)
class UnitPlan:
    """What every unit of one table run shares (picklable: a worker process gets a copy)."""

    data: str | None
    out: Path
    seeds: int
    cr: float
    snr: float
    bits: int
    backbone: str
    weights: str
    cache_dir: Path | None
    max_per_class: int | None
    grid: str
    validator: str
    plot_task: str
    device: str
    overrides: dict


def _cost(ch: str, src: str, tgt: str, unit: str, sizes: dict[str, int], classes: list[str], seeds: int,
          grid: str) -> float:
    """Model-steps x batch of a unit (its arithmetic, up to a constant): the order of a parallel run."""
    if unit == "sc-da":
        return float("inf")  # minutes of GAN training: start it first
    job = _job(unit, system_config(classes, backbone="mobilenet_v2", weights="none", cr=0.1, channel=ch, bits=2,
                                   snr_db=5.0), seeds, "cpu", grid, "im", {})
    n_s = int(sizes[src] * (1 - job.cfg.val_fraction))
    steps = job.cfg.epochs * max(1, (n_s if job.cfg.steps_per_epoch == "source" else max(n_s, sizes[tgt]))
                                 // job.cfg.batch_size)
    models = seeds * max(1, int(np.prod([len(v) for v in job.grid.values()]))) if job.grid else seeds
    return float(steps * models * job.cfg.batch_size)


def _train_unit(plan: UnitPlan, env: dict, ch: str, src: str, tgt: str, unit: str) -> tuple[str, str]:
    """Train one unit, store its record (and the plot task's models); returns (key, log line)."""
    store, out = ResultStore(plan.out), plan.out
    key = f"{ch}/{src}->{tgt}/{unit}"
    sys_cfg = system_config(env["classes"], backbone=plan.backbone, weights=plan.weights, cr=plan.cr, channel=ch,
                            bits=plan.bits, snr_db=plan.snr)
    job = _job(unit, sys_cfg, plan.seeds, plan.device, plan.grid, plan.validator, plan.overrides)
    ctx = {"folder": env["folder"], "source_domain": src, "target_domain": tgt, "max_per_class": plan.max_per_class,
           "cache_dir": plan.cache_dir, "extractor": env["extractor"], "out": out / "scda" / f"{ch}-{src}-{tgt}"}
    sets = env["sets"]
    t0, c0 = time.perf_counter(), time.process_time()
    result = run_job(job, sets[src], sets[tgt], context=ctx)
    rows = _rows(result, sets[src], sets[tgt])
    secs = time.perf_counter() - t0
    store.put(key, {"channel": ch, "source": src, "target": tgt, "unit": unit, "seeds": plan.seeds,
                    "seconds": secs, "cpu_seconds": time.process_time() - c0, "settings": job.cfg.to_dict() | {"grid": job.grid, "select": job.select},
                    "candidates": rows})
    if (src, tgt) == tuple(plan.plot_task.split("->")) and unit in ("paper", "auto"):
        for c in result.candidates:
            if c.seed == job.cfg.seed and (unit == "paper" and not c.params.get("lambda_uda")):
                store.save_model(f"{ch}/{src}->{tgt}/test-d", c.system)
            if c.seed == job.cfg.seed and unit == "auto" and c.chosen:
                store.save_model(f"{ch}/{src}->{tgt}/dasein-s1-auto", c.teacher or c.system)
    cols = [c for c in COLUMNS if UNIT_OF[c] == unit]
    return key, f"{key}: {len(rows)} models in {secs:.0f} s; " + ", ".join(
        f"{col} {100 * np.mean(v):.1f}" for col in cols for v in [column_values(rows, col, job)] if v)


_WORKER_ENV: dict = {}


def _worker_init(plan: UnitPlan, domains: list[str]) -> None:
    """A worker process: one torch thread, the domains' features from the (warm) cache."""
    import os

    os.environ["EDGE_EMU_THREADS"] = "1"
    from ..pipeline import configure_torch

    configure_torch()
    folder, sets, _ = load_domains(plan.data, domains, backbone=plan.backbone, weights=plan.weights,
                                   cache_dir=plan.cache_dir, max_per_class=plan.max_per_class, device=plan.device,
                                   show_progress=False)
    _WORKER_ENV.update(folder=folder, sets=sets, classes=list(folder.classes),
                       extractor=getattr(load_domains, "last_extractor", None))


def _worker_unit(plan: UnitPlan, ch: str, src: str, tgt: str, unit: str) -> tuple[str, str]:
    return _train_unit(plan, _WORKER_ENV, ch, src, tgt, unit)


def _run_units(plan: UnitPlan, env: dict, todo: list[tuple], jobs: int, needed: list[str], bar) -> None:
    """Train the units ``todo`` here (``jobs`` 1) or in ``jobs`` worker processes, costliest first."""
    done = 0
    if jobs <= 1:
        for item in todo:
            key, line = _train_unit(plan, env, *item)
            log_line(plan.out, line)
            done += 1
            bar(done, info=key)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    sizes = {d: len(fs) for d, fs in env["sets"].items()}
    todo = sorted(todo, key=lambda it: -_cost(*it, sizes, env["classes"], plan.seeds, plan.grid))
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                             initargs=(plan, needed)) as pool:
        futures = {pool.submit(_worker_unit, plan, *item): item for item in todo}
        for fut in as_completed(futures):
            key, line = fut.result()
            log_line(plan.out, line)
            done += 1
            bar(done, info=key)


def run_table(*, data: str | None, out: Path, seeds: int = 3, tasks: Sequence[str] | None = None,
              channels: Sequence[str] = ("analog", "digital"), columns: Sequence[str] | None = None,
              cr: float = 0.1, snr: float = 5.0, bits: int = 2, backbone: str = "mobilenet_v2",
              weights: str = "imagenet", cache_dir: Path | None = None, max_per_class: int | None = None,
              grid: str = TABLE_GRID, validator: str = "im", scda_tasks: Sequence[str] | None = None,
              plot_task: str = "photo->art_painting", device: str = "cpu", show_progress: bool | None = None,
              report_only: bool = False, overrides: dict | None = None, jobs: int = 1) -> dict:
    """Run (or, with ``report_only``, only summarise) the table; returns the summary written to table.json.

    ``jobs``: worker processes training units side by side (one torch thread each; on a CPU, one
    per core). Each unit is stored when it ends, so a stopped run resumes where it stopped."""
    from ..pipeline import configure_torch, open_dataset

    configure_torch()
    out = Path(out)
    store = ResultStore(out)
    columns = list(columns or [c for c in COLUMNS if c != "sc-da" or scda_tasks])
    for c in columns:
        if c not in COLUMNS:
            raise ConfigError(f"unknown table column {c!r}; choose from {', '.join(COLUMNS)}")
    for ch in channels:
        if ch not in ("analog", "digital"):
            raise ConfigError(f"unknown channel {ch!r}; choose analog or digital")
    if seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if jobs < 1:
        raise ConfigError("--jobs must be >= 1")
    overrides = dict(overrides or {})
    parse_grid(grid)
    domains = list(open_dataset(data).domains)
    task_list = parse_tasks(tasks, domains)
    scda_list = parse_tasks(scda_tasks, domains) if scda_tasks else []
    needed = sorted({d for st in task_list for d in st}, key=domains.index)
    folder, sets, weights_id = load_domains(data, needed, backbone=backbone, weights=weights, cache_dir=cache_dir,
                                            max_per_class=max_per_class, device=device, show_progress=show_progress)
    env = {"folder": folder, "sets": sets, "classes": list(folder.classes),
           "extractor": getattr(load_domains, "last_extractor", None)}
    classes = env["classes"]
    units = [u for u in ("auto", "dann", "paper", "sc-da") if u in {UNIT_OF[c] for c in columns}]
    plan = [(ch, s, t, u) for ch in channels for u in units for (s, t) in task_list  # the paper's method first
            if u != "sc-da" or (s, t) in scda_list]
    todo = [] if report_only else [it for it in plan if (store.get(f"{it[0]}/{it[1]}->{it[2]}/{it[3]}") or {})
                                   .get("seeds", 0) < seeds]
    shared = UnitPlan(data=data, out=out, seeds=seeds, cr=cr, snr=snr, bits=bits, backbone=backbone, weights=weights,
                      cache_dir=cache_dir, max_per_class=max_per_class, grid=grid, validator=validator,
                      plot_task=plot_task, device=device, overrides=overrides)
    t_start = time.perf_counter()
    if todo:
        log_line(out, f"{len(todo)} of {len(plan)} units to train, {min(jobs, len(todo))} at a time")
    with progress_bar("table", len(todo), show_progress) as bar:
        _run_units(shared, env, todo, jobs, needed, bar)
    summary = summarize_table(out, classes=classes, channels=channels, tasks=task_list, columns=columns, sets=sets,
                              plot_task=plot_task, snr=snr,
                              settings={"cr": cr, "snr_db": snr, "bits": bits, "seeds": seeds, "backbone": backbone,
                                        "weights": weights_id, "data": str(folder.root), "grid": grid,
                                        "validator": validator, "overrides": overrides})
    summary["wall_seconds_this_run"] = time.perf_counter() - t_start
    summary["units_trained_this_run"], summary["jobs"] = len(todo), jobs
    write_json(out / "table.json", summary)
    return summary


def column_values(rows: list[dict], column: str, job: AdaptJob | None = None, dsan_lambda: float = 0.5) -> list[float]:
    """The per-seed target accuracies of ``column`` among a job's candidate rows."""
    if column in ("test-d", "dasein-s1-paper"):
        want_zero = column == "test-d"
        return [r["target_accuracy"] for r in rows if (not r["params"].get("lambda_uda")) == want_zero]
    if column in ("dann", "sc-da"):
        return [r["target_accuracy"] for r in rows]
    if column in ("dasein-s1-dsan", "test-d-dsan"):
        lam = 0.0 if column == "test-d-dsan" else job.cfg.lambda_uda if job is not None else dsan_lambda
        return [r.get("step1_target_accuracy", r["target_accuracy"]) for r in rows
                if r["params"].get("lambda_uda") == lam and len(r["params"]) == 1]
    chosen = [r for r in rows if r["chosen"]]
    if column == "dasein-s1-auto":
        return [r.get("step1_target_accuracy", r["target_accuracy"]) for r in chosen]
    return [r["target_accuracy"] for r in chosen]  # dasein


def summarize_table(out: Path, *, classes, channels, tasks, columns, sets, plot_task, snr, settings) -> dict:
    store = ResultStore(out)
    seeds = int(settings["seeds"])
    summary: dict = {"experiment": "table", "command": command_line(), "machine": machine_info(),
                     "settings": settings, "channels": {}}
    md = [f"# PACS: target accuracy (%) at CR {settings['cr']}, all links {snr:g} dB "
          f"({settings['backbone']} frozen features, last epoch, mean ± std over {seeds} seed(s), "
          f"each the mean of 3 channel-noise draws)", "",
          f"Command: `{summary['command']}`  "]
    m = summary["machine"]
    md.append(f"Machine: {m['cpu']} ({m['cores']} cores, {m.get('threads', '?')} torch thread(s)), "
              f"GPU: {'yes' if m['gpu'] else 'no'}, torch {m['torch']}  ")
    md.append(f"Selection: validator `{settings['validator']}` over `{settings['grid']}` (dsan preset), "
              f"no target label read.")
    for ch in channels:
        rows, means = [], {c: [] for c in columns}
        for (s, t) in tasks:
            row = {"task": f"{s}->{t}"}
            for c in columns:
                rec = store.get(f"{ch}/{s}->{t}/{UNIT_OF[c]}")
                vals = column_values(rec["candidates"], c) if rec else []
                row[c] = {"mean": mean_std(vals)[0] if vals else None, "std": mean_std(vals)[1] if vals else None,
                          "n": len(vals), "values": vals}
                if vals:
                    means[c].append(mean_std(vals)[0])
            rows.append(row)
        complete = {c: len(means[c]) == len(tasks) for c in columns}
        avg = {c: (float(np.mean(v)) if v else None) for c, v in means.items()}
        summary["channels"][ch] = {"rows": rows, "average": avg, "average_complete": complete}
        if not any(means.values()):
            continue
        title = "analog (AWGN)" if ch == "analog" else f"digital (q_b = {settings['bits']}, QPSK)"
        md += ["", f"## {title}", "", "| Task | " + " | ".join(NAMES[c] for c in columns) + " |",
               "|---|" + "---|" * len(columns)]
        for row in rows:
            cells = ["n/a" if not row[c]["n"] else fmt_pm(row[c]["values"]) for c in columns]
            md.append(f"| {row['task'].replace('->', '→')} | " + " | ".join(cells) + " |")
        md.append("| **Avg** | " + " | ".join(
            ("n/a" if avg[c] is None else f"**{100 * avg[c]:.2f}**"
             + ("" if complete[c] else f" ({len(means[c])}/{len(tasks)} tasks)")) for c in columns) + " |")
    (out / "table.md").write_text("\n".join(md) + "\n")
    _table_plots(out, store, classes, channels, plot_task, sets, snr, summary, columns)
    return summary


def _table_plots(out: Path, store: ResultStore, classes, channels, plot_task, sets, snr, summary, columns) -> None:
    from .plots import plot_curves, plot_lines, plot_tsne
    from .tsne import tsne

    pngs = []
    panels = {}
    for ch in channels:
        series = {}
        for c in columns:
            xs, ys, es = [], [], []
            for i, r in enumerate(summary["channels"][ch]["rows"]):
                if r[c]["n"]:
                    xs.append(i), ys.append(100 * r[c]["mean"]), es.append(100 * r[c]["std"])
            if xs:
                series[NAMES[c]] = (xs, ys, es)
        if series:
            panels[ch] = series
    if panels:
        p = out / "table-tasks.png"
        plot_lines(panels, p, xlabel="task index (order of table.md)", title="PACS, CR 0.1, 5 dB")
        pngs.append(p.name)
    src, tgt = plot_task.split("->")
    for ch in channels:
        hists, emb = {}, {}
        for unit, col in (("paper", "test-d"), ("dann", "dann"), ("auto", "dasein")):
            rec = store.get(f"{ch}/{src}->{tgt}/{unit}")
            if not rec:
                continue
            first = [r for r in rec["candidates"] if r["seed"] == min(x["seed"] for x in rec["candidates"])]
            pick = ([r for r in first if not r["params"].get("lambda_uda")] if col == "test-d" else
                    [r for r in first if r["chosen"]] if col == "dasein" else first)
            if pick:
                r = pick[0]
                hists[NAMES[col]] = r["history"]
                cm = np.asarray(r["confusion_matrix"])
                p = out / f"confusion-{ch}-{col}-{src}-{tgt}.png"
                plot_confusion(cm, classes, p, title=f"{NAMES[col]} {src}→{tgt} ({ch}): {np.trace(cm) / max(cm.sum(), 1):.1%}")
                pngs.append(p.name)
        if hists:
            p = out / f"curves-{ch}-{src}-{tgt}.png"
            plot_curves(hists, p, title=f"{src}→{tgt}, {ch}, first seed (training losses; no target label)")
            pngs.append(p.name)
        for col, label in (("test-d", "Test-d (before adaptation)"), ("dasein-s1-auto", "DASEIN-S1 auto (after)")):
            system = store.load_model(f"{ch}/{src}->{tgt}/{col}")
            if system is not None and tgt in sets:
                z, y = received_features(system, sets[tgt], snr, seed=0)
                emb[label] = (tsne(z, seed=0), y)
        if emb:
            p = out / f"tsne-{ch}-{src}-{tgt}.png"
            plot_tsne(emb, classes, p, title=f"t-SNE of received target features z_hat, {src}→{tgt} ({ch})")
            pngs.append(p.name)
    summary["plots"] = pngs
