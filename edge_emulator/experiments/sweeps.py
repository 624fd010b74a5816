"""`edge-emu experiment snr-sweep | cr-sweep | bits-sweep`: the paper's accuracy-vs-SNR figures and
its bandwidth-accuracy trade-offs (Figs. ex2, ex4_cr_acc, bit_acc) on one PACS task.

Models trained at the source SNR (Test-d, DANN, DASEIN-S1) do not depend on the target SNR: each
is trained once and deployed at every target SNR. DASEIN's step 2 runs once per target SNR from
the saved step-1 model (the teacher).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..adapt import AdaptConfig
from ..channels.link import is_fading, link_overrides, link_record
from ..config import ConfigError, write_json
from ..metrics import confusion_matrix, plot_confusion
from ..progress import progress_bar
from .common import (ResultStore, accuracy_at, command_line, distil, fit, fmt_pm, load_domains, log_line, machine_info,
                     mean_std, received_features, system_config, thin_history)
from .table import parse_tasks

SWEEP_SNRS = (-20.0, -15.0, -10.0, -5.0, 0.0, 5.0)


def channel_key(channel: str, link: dict) -> str:
    """The channel part of a sweep's result keys: ``analog`` for AWGN (the keys of earlier runs), else
    ``analog-rayleigh``, with ``-k4`` (Rician K), ``-coh8``, ``-est4`` (estimated CSI, pilots),
    ``-sh6`` (shadowing dB) where set."""
    from ..config import SystemConfig

    c = SystemConfig(num_classes=2, feature_dim=1, **link)
    if not is_fading(c):
        return channel
    parts = [channel, c.fading]
    if c.fading == "rician":
        parts.append(f"k{c.rician_k:g}")
    if c.coherence != 1:
        parts.append(f"coh{c.coherence}")
    if c.csi == "estimated":
        parts.append(f"est{c.pilots}")
    if c.shadowing_db:
        parts.append(f"sh{c.shadowing_db:g}")
    if c.equalizer != "zf":
        parts.append(c.equalizer)
    return "-".join(parts)


def _setup(data, out, task, backbone, weights, cache_dir, max_per_class, device, show_progress):
    from ..pipeline import configure_torch

    configure_torch()
    from ..pipeline import open_dataset

    tasks = parse_tasks([task], open_dataset(data).domains)
    if len(tasks) != 1:
        raise ConfigError(f"a sweep runs on one task, got {len(tasks)}")
    (src, tgt), = tasks
    folder, sets, weights_id = load_domains(data, [src, tgt], backbone=backbone, weights=weights, cache_dir=cache_dir,
                                            max_per_class=max_per_class, device=device, show_progress=show_progress)
    return folder, sets, weights_id, src, tgt, ResultStore(Path(out))


def _fmt(v: float) -> str:
    return f"{v:g}"


def _s1_model(store, key, sys_cfg, train, target, cfg, snr_src, out, curves=True):
    """The DASEIN-S1 model (trained once, saved) and its stored record."""
    system = store.load_model(key)
    rec = store.get(key)
    if system is None or rec is None:
        system, hist, secs = fit("dasein-s1", sys_cfg, train, target, cfg)
        store.save_model(key, system)
        rec = store.put(key, {"method": "dasein-s1", "seconds": secs, "history": thin_history(hist["epochs"])})
        log_line(out, f"{key}: trained ({secs:.0f} s)")
    return system, rec


def _dasein_point(store, key, teacher, train, target, cfg, snr_t, out, keep=False):
    rec = store.get(key)
    if rec is not None and not keep:
        return rec, None
    student, hist, secs = distil(teacher, train, target, cfg, snr_t)
    acc, pred = accuracy_at(student, target, snr_t, cfg.seed)
    if rec is None:
        rec = store.put(key, {"target_accuracy": acc, "seconds": secs, "history": thin_history(hist),
                              "confusion_matrix": confusion_matrix(pred, target.y, len(target.classes)).tolist()})
        log_line(out, f"{key}: {100 * acc:.1f} % ({secs:.0f} s)")
    return rec, student


def run_snr_sweep(*, data: str | None, out: Path, seeds: int = 1, task: str = "photo->art_painting",
                  epochs: int | None = None, preset: str = "paper", overrides: dict | None = None, finetune_epochs: int | None = None, crs: Sequence[float] = (0.1, 0.25),
                  snrs: Sequence[float] = SWEEP_SNRS, snr_source: float = 5.0, channel: str = "analog",
                  bits: int = 2, kd_directions: Sequence[str] = ("hinton", "paper"),
                  methods: Sequence[str] = ("test-d", "dann", "dasein-s1", "dasein", "ideal"),
                  ideal_snrs: Sequence[float] | None = None, backbone: str = "mobilenet_v2", weights: str = "imagenet",
                  cache_dir: Path | None = None, max_per_class: int | None = None, device: str = "cpu",
                  show_progress: bool | None = None, link: dict | None = None) -> dict:
    """``link``: the link model of every model's training and evaluation (SystemConfig link fields,
    channels/link.py; None: AWGN). Fading results are stored under their own keys (``snr/analog-
    rayleigh/...``), so an AWGN sweep and a fading sweep may share an ``out`` folder."""
    for d in kd_directions:
        if d not in ("hinton", "paper"):
            raise ConfigError(f"unknown KD direction {d!r}; choose hinton or paper")
    link = link_overrides(channel, **(link or {}))
    chan = channel_key(channel, link)
    folder, sets, weights_id, src, tgt, store = _setup(data, out, task, backbone, weights, cache_dir, max_per_class,
                                                       device, show_progress)
    out = Path(out)
    classes = list(folder.classes)
    snrs = [float(s) for s in snrs]
    ideal_snrs = [float(s) for s in ([float("inf")] if ideal_snrs is None else ideal_snrs)]
    target = sets[tgt]
    t_start = time.perf_counter()
    with progress_bar("snr-sweep", seeds * len(crs), show_progress) as bar:
        for s in range(seeds):
            train = sets[src]  # the job holds out cfg.val_fraction itself, seeded
            for ci, cr in enumerate(crs):
                sys_cfg = system_config(classes, backbone=backbone, weights=weights, cr=cr, channel=channel,
                                        bits=bits, snr_db=snr_source, **link)
                base = AdaptConfig.from_preset(preset, epochs=epochs, seed=s, device=device,
                                               finetune_epochs=finetune_epochs, **(overrides or {}))
                pre = f"snr/{chan}/cr{_fmt(cr)}"
                for m in ("test-d", "dann"):
                    if m not in methods:
                        continue
                    key = f"{pre}/{m}/seed{s}"
                    if store.get(key) is None:
                        system, hist, secs = fit(m, sys_cfg, train, target, copy.deepcopy(base))
                        accs = {_fmt(v): accuracy_at(system, target, v, s)[0] for v in snrs}
                        store.put(key, {"method": m, "cr": cr, "seed": s, "seconds": secs, "accuracy": accs,
                                        "history": thin_history(hist["epochs"])})
                        log_line(out, f"{key}: " + " ".join(f"{k}:{100 * a:.1f}" for k, a in accs.items()))
                if "dasein-s1" in methods or "dasein" in methods:
                    key = f"{pre}/dasein-s1/seed{s}"
                    teacher, rec = _s1_model(store, key, sys_cfg, train, target, copy.deepcopy(base),
                                             [snr_source] * 4, out)
                    if "accuracy" not in rec:
                        rec["accuracy"] = {_fmt(v): accuracy_at(teacher, target, v, s)[0] for v in snrs}
                        store.put(key, rec)
                    if "dasein" in methods:
                        for d in kd_directions:
                            for v in snrs:
                                cfg = copy.deepcopy(base)
                                cfg.kd_direction = d
                                _dasein_point(store, f"{pre}/dasein-{d}/snr{_fmt(v)}/seed{s}", teacher, train,
                                              target, cfg, [v] * 4, out)
                done = s * len(crs) + ci + 1
                bar(done, info=f"seed {s} CR {cr}")
            if "ideal" in methods:
                for v in ideal_snrs:
                    key = f"snr/{chan}/ideal/snr{_fmt(v)}/seed{s}"
                    if store.get(key) is None:
                        sys_cfg = system_config(classes, backbone=backbone, weights=weights, cr=1.0, channel=channel,
                                                bits=bits, snr_db=v, **link)
                        cfg = copy.deepcopy(base)
                        system, hist, secs = fit("dasein-s1", sys_cfg, train, target, cfg, snr_target=[v] * 4)
                        acc = accuracy_at(system, target, v, s)[0]
                        store.put(key, {"method": "ideal", "cr": 1.0, "snr": v, "seed": s, "seconds": secs,
                                        "target_accuracy": acc, "history": thin_history(hist["epochs"])})
                        log_line(out, f"{key}: {100 * acc:.1f} % ({secs:.0f} s)")
    summary = summarize_snr_sweep(out, src=src, tgt=tgt, classes=classes, sets=sets, seeds=seeds, crs=crs, snrs=snrs,
                                  ideal_snrs=ideal_snrs, channel=chan, kd_directions=kd_directions,
                                  settings={"task": f"{src}->{tgt}", "snr_db_source": snr_source, "channel": channel,
                                            "link": link_record(sys_cfg),
                                            "bits": bits, "epochs": base.epochs, "seeds": seeds, "backbone": backbone,
                                            "preset": preset, "overrides": overrides or {},
                                            "weights": weights_id, "crs": list(crs), "snrs": snrs,
                                            "finetune_epochs": AdaptConfig(finetune_epochs=finetune_epochs).e_f(channel)})
    summary["wall_seconds_this_run"] = time.perf_counter() - t_start
    write_json(out / "snr-sweep.json", summary)
    return summary


def summarize_snr_sweep(out, *, src, tgt, classes, sets, seeds, crs, snrs, ideal_snrs, channel, kd_directions,
                        settings) -> dict:
    from .plots import plot_curves, plot_lines, plot_tsne
    from .tsne import tsne

    store = ResultStore(out)
    res: dict = {"experiment": "snr-sweep", "command": command_line(), "machine": machine_info(),
                 "settings": settings, "curves": {}}
    panels = {}
    md = [f"# Accuracy vs target SNR, {src}→{tgt} ({channel}, source SNR {settings['snr_db_source']:g} dB, "
          f"E = {settings['epochs']}, E_f = {settings['finetune_epochs']}, mean ± std over {seeds} seed(s))", "",
          f"Command: `{res['command']}`  ",
          f"Machine: {res['machine']['cpu']} ({res['machine']['cores']} cores, {res['machine'].get('threads', '?')} torch thread(s)), GPU: {'yes' if res['machine']['gpu'] else 'no'}", ""]
    ideal = {}
    for v in ideal_snrs:
        vals = [r["target_accuracy"] for k in range(seeds) if (r := store.get(f"snr/{channel}/ideal/snr{_fmt(v)}/seed{k}"))]
        if vals:
            ideal[v] = vals
    for cr in crs:
        pre = f"snr/{channel}/cr{_fmt(cr)}"
        series: dict = {}
        table: dict = {}
        for m in ("test-d", "dann", "dasein-s1"):
            per = {v: [r["accuracy"][_fmt(v)] for k in range(seeds)
                       if (r := store.get(f"{pre}/{m}/seed{k}")) and "accuracy" in r and _fmt(v) in r["accuracy"]]
                   for v in snrs}
            table[m] = per
        for d in kd_directions:
            name = "dasein" if d == "hinton" else "dasein-paper"
            table[name] = {v: [r["target_accuracy"] for k in range(seeds)
                               if (r := store.get(f"{pre}/dasein-{d}/snr{_fmt(v)}/seed{k}"))] for v in snrs}
        if ideal:  # CR 1 trained and tested without noise (+inf dB): one reference for every SNR
            table["ideal"] = {v: ideal.get(v, ideal.get(float("inf"), [])) for v in snrs}
        for m, per in table.items():
            xs = [v for v in snrs if per.get(v)]
            if xs:
                series[m] = (xs, [100 * mean_std(per[v])[0] for v in xs], [100 * mean_std(per[v])[1] for v in xs])
        panels[f"CR = {cr:g}"] = series
        res[f"cr{_fmt(cr)}"] = {m: {_fmt(v): per[v] for v in snrs} for m, per in table.items()}
        cols = list(table)
        md += [f"## CR = {cr:g}", "", "| target SNR (dB) | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for v in snrs:
            cells = [fmt_pm(table[m][v]) if table[m].get(v) else "–" for m in cols]
            md.append(f"| {v:g} | " + " | ".join(cells) + " |")
        md.append("")
        # DASEIN curves at the harshest SNR tried (like the paper's Fig. trend b), seed 0
        for v in sorted(snrs)[:2]:
            s1 = store.get(f"{pre}/dasein-s1/seed0")
            s2 = store.get(f"{pre}/dasein-hinton/snr{_fmt(v)}/seed0")
            if s1 and s2:
                p = out / f"curves-dasein-cr{_fmt(cr)}-snr{_fmt(v)}.png"
                plot_curves({"dasein": s1["history"] + s2["history"]}, p,
                            title=f"DASEIN {src}→{tgt}, CR {cr:g}: step 1 at {settings['snr_db_source']:g} dB "
                                  f"(target accuracy at 5 dB), step 2 at {v:g} dB")
                res["curves"][p.name] = True
    if panels:
        plot_lines(panels, out / "snr-sweep.png", xlabel="target SNR (dB)",
                   title=f"{src}→{tgt}, {channel}, source SNR {settings['snr_db_source']:g} dB")
    # confusion + t-SNE at -15 dB: DASEIN-S1 deployed as is vs DASEIN, CR 0.1 seed 0
    cr0 = crs[0]
    pre = f"snr/{channel}/cr{_fmt(cr0)}"
    v = -15.0 if -15.0 in snrs else min(snrs)
    teacher = store.load_model(f"{pre}/dasein-s1/seed0")
    rec = store.get(f"{pre}/dasein-hinton/snr{_fmt(v)}/seed0")
    if teacher is not None and rec is not None:
        cm = np.asarray(rec["confusion_matrix"])
        plot_confusion(cm, classes, out / f"confusion-dasein-cr{_fmt(cr0)}-snr{_fmt(v)}.png",
                       title=f"DASEIN {src}→{tgt} at {v:g} dB: {np.trace(cm) / cm.sum():.1%}")
        acc, pred = accuracy_at(teacher, sets[tgt], v, 0)
        plot_confusion(confusion_matrix(pred, sets[tgt].y, len(classes)), classes,
                       out / f"confusion-dasein-s1-cr{_fmt(cr0)}-snr{_fmt(v)}.png",
                       title=f"DASEIN-S1 {src}→{tgt} at {v:g} dB: {acc:.1%}")
        # the student again (deterministic: same seed) for its features
        train = sets[src]
        cfg = AdaptConfig.from_preset(settings.get("preset", "paper"), epochs=settings["epochs"], seed=0,
                                      finetune_epochs=settings["finetune_epochs"], **settings.get("overrides", {}))
        _, student = _dasein_point(store, f"{pre}/dasein-hinton/snr{_fmt(v)}/seed0", teacher, train, sets[tgt], cfg,
                                   [v] * 4, out, keep=True)
        emb = {}
        z, y = received_features(teacher, sets[tgt], v, seed=0)
        emb[f"DASEIN-S1 at {v:g} dB (before KD)"] = (tsne(z, seed=0), y)
        z, y = received_features(student, sets[tgt], v, seed=0)
        emb[f"DASEIN at {v:g} dB (after KD)"] = (tsne(z, seed=0), y)
        plot_tsne(emb, classes, out / f"tsne-cr{_fmt(cr0)}-snr{_fmt(v)}.png",
                  title=f"t-SNE of received target features, {src}→{tgt}, CR {cr0:g}")
    (out / "snr-sweep.md").write_text("\n".join(md) + "\n")
    return res


def _tradeoff(kind: str, *, data, out, task, values, snrs, seeds, epochs, finetune_epochs, snr_source, channel,
              bits, cr, kd_direction, backbone, weights, cache_dir, max_per_class, device, show_progress,
              preset: str = "paper", overrides: dict | None = None) -> dict:
    from .plots import plot_lines

    folder, sets, weights_id, src, tgt, store = _setup(data, out, task, backbone, weights, cache_dir, max_per_class,
                                                       device, show_progress)
    out = Path(out)
    classes = list(folder.classes)
    target = sets[tgt]
    snrs = [float(v) for v in snrs]
    t_start = time.perf_counter()
    with progress_bar(kind, seeds * len(values), show_progress) as bar:
        for s in range(seeds):
            train = sets[src]
            for i, val in enumerate(values):
                c, b = (float(val), bits) if kind == "cr-sweep" else (cr, int(val))
                ch = channel if kind == "cr-sweep" else "digital"
                sys_cfg = system_config(classes, backbone=backbone, weights=weights, cr=c, channel=ch, bits=b,
                                        snr_db=snr_source)
                base = AdaptConfig.from_preset(preset, epochs=epochs, seed=s, device=device,
                                               finetune_epochs=finetune_epochs, kd_direction=kd_direction,
                                               **(overrides or {}))
                pre = f"{kind}/{ch}/cr{_fmt(c)}/qb{b}"
                teacher, rec = _s1_model(store, f"{pre}/dasein-s1/seed{s}", sys_cfg, train, target,
                                         copy.deepcopy(base), [snr_source] * 4, out, curves=False)
                if "accuracy" not in rec:
                    rec["accuracy"] = {_fmt(v): accuracy_at(teacher, target, v, s)[0] for v in snrs}
                    store.put(f"{pre}/dasein-s1/seed{s}", rec)
                for v in snrs:
                    if v == snr_source:
                        continue  # no channel change: DASEIN = DASEIN-S1
                    _dasein_point(store, f"{pre}/dasein/snr{_fmt(v)}/seed{s}", teacher, train, target,
                                  copy.deepcopy(base), [v] * 4, out)
                bar(s * len(values) + i + 1, info=f"{kind} {val}")
    # summary
    res: dict = {"experiment": kind, "command": command_line(), "machine": machine_info(),
                 "settings": {"task": f"{src}->{tgt}", "values": list(values), "snrs": snrs, "seeds": seeds,
                              "epochs": epochs, "preset": preset, "overrides": overrides or {}, "snr_db_source": snr_source, "channel": channel if kind == "cr-sweep" else "digital",
                              "bits": bits, "cr": cr, "kd_direction": kd_direction, "backbone": backbone,
                              "weights": weights_id},
                 "dasein": {}, "dasein-s1": {}}
    xlabel = "CR (a_out / a_in)" if kind == "cr-sweep" else "q_b (bits)"
    series_d, series_s1 = {}, {}
    md = [f"# {kind}: DASEIN target accuracy (%), {src}→{tgt}, source SNR {snr_source:g} dB "
          f"(mean over {seeds} seed(s); at the source SNR DASEIN = DASEIN-S1)", "",
          f"Command: `{res['command']}`  ",
          f"Machine: {res['machine']['cpu']} ({res['machine']['cores']} cores, {res['machine'].get('threads', '?')} torch thread(s)), GPU: {'yes' if res['machine']['gpu'] else 'no'}", "",
          f"| {xlabel} | " + " | ".join(f"{v:g} dB" for v in snrs) + " | DASEIN-S1 at " + " / ".join(f"{v:g}" for v in snrs) + " dB |",
          "|---|" + "---|" * (len(snrs) + 1)]
    for val in values:
        c, b = (float(val), bits) if kind == "cr-sweep" else (cr, int(val))
        ch = channel if kind == "cr-sweep" else "digital"
        pre = f"{kind}/{ch}/cr{_fmt(c)}/qb{b}"
        row_d, row_s1 = [], []
        for v in snrs:
            s1 = [r["accuracy"][_fmt(v)] for k in range(seeds) if (r := store.get(f"{pre}/dasein-s1/seed{k}")) and "accuracy" in r]
            if v == snr_source:
                d = s1
            else:
                d = [r["target_accuracy"] for k in range(seeds) if (r := store.get(f"{pre}/dasein/snr{_fmt(v)}/seed{k}"))]
            res["dasein"].setdefault(_fmt(v), {})[_fmt(val)] = d
            res["dasein-s1"].setdefault(_fmt(v), {})[_fmt(val)] = s1
            row_d.append(f"{100 * mean_std(d)[0]:.2f}" if d else "–")
            row_s1.append(f"{100 * mean_std(s1)[0]:.1f}" if s1 else "–")
        md.append(f"| {val:g} | " + " | ".join(row_d) + " | " + " / ".join(row_s1) + " |")
    for v in snrs:
        xs = [val for val in values if res["dasein"][_fmt(v)][_fmt(val)]]
        if xs:
            series_d[f"DASEIN {v:g} dB"] = (xs, [100 * mean_std(res["dasein"][_fmt(v)][_fmt(x)])[0] for x in xs], None)
        xs1 = [val for val in values if res["dasein-s1"][_fmt(v)][_fmt(val)]]
        if xs1 and v != snr_source:
            series_s1[f"DASEIN-S1 {v:g} dB"] = (xs1, [100 * mean_std(res["dasein-s1"][_fmt(v)][_fmt(x)])[0] for x in xs1], None)
    if series_d:
        plot_lines({"DASEIN": series_d, "DASEIN-S1 (no KD step)": series_s1}, out / f"{kind}.png", xlabel=xlabel,
                   title=f"{src}→{tgt}, source SNR {snr_source:g} dB")
    (out / f"{kind}.md").write_text("\n".join(md) + "\n")
    res["wall_seconds_this_run"] = time.perf_counter() - t_start
    write_json(out / f"{kind}.json", res)
    return res


def run_cr_sweep(*, data, out, task="photo->art_painting", crs=(0.05, 0.1, 0.25, 0.55, 1.0), snrs=(-20.0, -10.0, 5.0),
                 seeds=1, epochs=None, finetune_epochs=None, snr_source=5.0, channel="analog", bits=2,
                 kd_direction=None, backbone="mobilenet_v2", weights="imagenet", cache_dir=None,
                 max_per_class=None, device="cpu", show_progress=None, preset="paper", overrides=None) -> dict:
    for c in crs:
        if not 0 < float(c) <= 1:
            raise ConfigError(f"CR must be in (0, 1], got {c}")
    return _tradeoff("cr-sweep", data=data, out=out, task=task, values=list(crs), snrs=snrs, seeds=seeds, epochs=epochs,
                     finetune_epochs=finetune_epochs, snr_source=snr_source, channel=channel, bits=bits, cr=0.1,
                     kd_direction=kd_direction, backbone=backbone, weights=weights, cache_dir=cache_dir,
                     max_per_class=max_per_class, device=device, show_progress=show_progress, preset=preset,
                     overrides=overrides)


def run_bits_sweep(*, data, out, task="photo->art_painting", bits_list=(1, 2, 3, 4, 5, 6, 7, 8),
                   snrs=(-18.0, -10.0, 5.0), seeds=1, epochs=None, finetune_epochs=None, snr_source=5.0, cr=0.1,
                   kd_direction=None, backbone="mobilenet_v2", weights="imagenet", cache_dir=None,
                   max_per_class=None, device="cpu", show_progress=None, preset="paper", overrides=None) -> dict:
    for b in bits_list:
        if int(b) < 1:
            raise ConfigError(f"q_b must be >= 1, got {b}")
    return _tradeoff("bits-sweep", data=data, out=out, task=task, values=[int(b) for b in bits_list], snrs=snrs,
                     seeds=seeds, epochs=epochs, finetune_epochs=finetune_epochs, snr_source=snr_source,
                     channel="digital", bits=2, cr=cr, kd_direction=kd_direction, backbone=backbone, weights=weights,
                     cache_dir=cache_dir, max_per_class=max_per_class, device=device, show_progress=show_progress,
                     preset=preset, overrides=overrides)
