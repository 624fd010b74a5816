"""Adaptation: DASEIN beats Test-d under a channel change, every method runs through the one job,
stacked training equals one-by-one training, presets and flags, label-free selection, target
labels never reach training or selection, and the CLI's one-line errors."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from typer.testing import CliRunner

from edge_emulator.adapt import METHODS, PRESETS, AdaptConfig, AdaptJob, report, run_job
from edge_emulator.adapt.data import UnlabeledSet
from edge_emulator.adapt.engine import Schedule
from edge_emulator.adapt.select import parse_grid
from edge_emulator.cache import FeatureSet
from edge_emulator.cli import app
from edge_emulator.config import SystemConfig

runner = CliRunner()
C, K, A_IN = 4, 4, 48


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    # tiny matrices: one thread is several times faster than two on a shared 2-core machine
    monkeypatch.setenv("EDGE_EMU_THREADS", "1")  # configure_torch() of the commands
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _domains(seed: int = 0, n_s: int = 160, n_t: int = 160):
    """Synthetic cached features: class prototypes per device; the target is shifted and rescaled."""
    g = torch.Generator().manual_seed(seed)
    proto = torch.randn(C, K, A_IN, generator=g)

    def make(n, shift, scale):
        y = torch.arange(n) % C
        x = (proto[y] * scale + shift + 0.7 * torch.randn(n, K, A_IN, generator=g)).relu()
        return FeatureSet(x, y, "d", [f"c{i}" for i in range(C)])

    return make(n_s, 0.0, 1.0), make(n_t, 0.35, 0.8)


def _sys(cr=0.25, snr=5.0, channel="analog") -> SystemConfig:
    return SystemConfig(num_classes=C, classes=[f"c{i}" for i in range(C)], num_devices=K, backbone="resnet18",
                        weights="imagenet", feature_dim=A_IN, cr=cr, channel=channel, snr_db=snr)


def _cfg(**kw) -> AdaptConfig:
    base = dict(epochs=2, finetune_epochs=1, batch_size=16, val_fraction=0.0, eval_draws=1)
    base.update(kw)
    return AdaptConfig(**base)


def _acc(system, data) -> float:
    rows_sys = copy.deepcopy(system)
    from edge_emulator.adapt.job import accuracy_draws

    return accuracy_draws(rows_sys, data, rows_sys.cfg.snr_db, 123, 1)[0]


def test_dasein_beats_test_d_at_a_harsh_target_snr():
    src, tgt = _domains()
    gains = []
    for seed in (0, 1):
        cfg = _cfg(epochs=12, finetune_epochs=8, seed=seed)
        base = run_job(AdaptJob("test-d", _sys(0.5), cfg, snr_target=[-15.0] * K), src, tgt).system
        res = run_job(AdaptJob("dasein", _sys(0.5), cfg, snr_target=[-15.0] * K), src, tgt)
        ada = res.system
        assert [r["stage"] for r in res.candidates[0].history["epochs"]] == ["s1"] * 12 + ["s2"] * 8
        assert ada.cfg.snr_db == [-15.0] * K and base.cfg.snr_db == [-15.0] * K  # the deployed SNR, recorded
        gains.append(_acc(ada, tgt) - _acc(base, tgt))
    assert min(gains) > 0.03 and sum(gains) / len(gains) > 0.06, gains


@pytest.mark.parametrize("method", ["test-d", "dann", "dasein-s1", "dasein"])
def test_every_method_runs(method):
    src, tgt = _domains(n_s=48, n_t=40)
    res = run_job(AdaptJob(method, _sys(), _cfg(), seeds=2,
                           snr_target=[-5.0] * K), src, tgt)
    assert len(res.candidates) == 2
    for c in res.candidates:
        rows = c.history["epochs"]
        assert len(rows) == (3 if method == "dasein" else 2)
        assert all("loss" in r and "train_accuracy" in r for r in rows)
        assert not c.system.training and c.system.cfg.snr_db == [-5.0] * K


def test_digital_dasein_uses_e_f_10_by_default():
    src, tgt = _domains(n_s=32, n_t=32)
    res = run_job(AdaptJob("dasein", _sys(channel="digital"), _cfg(epochs=1, finetune_epochs=None),
                           snr_target=[0.0] * K), src, tgt)
    assert sum(r["stage"] == "s2" for r in res.candidates[0].history["epochs"]) == 10


def _params(system):
    return torch.cat([v.flatten() for v in system.head_state_dict().values() if v.dtype.is_floating_point])


@pytest.mark.parametrize("method", ["dasein-s1", "dasein"])
def test_stacked_training_equals_one_by_one(method):
    """Three seeds stacked in one pass give the parameters of three separate runs (50 steps each)."""
    src, tgt = _domains(n_s=160, n_t=160)
    # 160 // 16 = 10 steps an epoch: 5 epochs = 50 steps of step 1 (and 1 epoch = 10 of step 2)
    cfg = _cfg(epochs=5, finetune_epochs=1, lambda_uda=0.5)
    together = run_job(AdaptJob(method, _sys(), cfg, seeds=3, snr_target=[-5.0] * K), src, tgt).candidates
    for c in together:
        one_cfg = copy.deepcopy(cfg)
        one_cfg.seed = c.seed
        alone = run_job(AdaptJob(method, _sys(), one_cfg, seeds=1, snr_target=[-5.0] * K), src, tgt).candidates[0]
        assert (_params(c.system) - _params(alone.system)).abs().max() < 1e-5
        assert abs(_acc(c.system, tgt) - _acc(alone.system, tgt)) <= 0.005


def test_grid_candidates_are_independent_of_their_neighbours():
    src, tgt = _domains(n_s=64, n_t=64)
    grid = parse_grid("lambda_uda=0,0.5")
    both = run_job(AdaptJob("dasein-s1", _sys(), _cfg(), grid=grid), src, tgt).candidates
    solo = run_job(AdaptJob("dasein-s1", _sys(), _cfg(lambda_uda=0.5)), src, tgt).candidates[0]
    assert [c.params for c in both] == [{"lambda_uda": 0.0}, {"lambda_uda": 0.5}]
    assert (_params(both[1].system) - _params(solo.system)).abs().max() < 1e-5
    # lambda 0 is source-only training: the same as test-d
    td = run_job(AdaptJob("test-d", _sys(), _cfg()), src, tgt).candidates[0]
    assert (_params(both[0].system) - _params(td.system)).abs().max() < 1e-5


def _shuffled(fs: FeatureSet) -> FeatureSet:
    perm = torch.randperm(len(fs), generator=torch.Generator().manual_seed(5))
    return FeatureSet(fs.x.clone(), fs.y[perm], "d", fs.classes)


@pytest.mark.parametrize("validator", ["im", "snd", "dev", "src-acc"])
def test_selection_never_reads_target_labels(validator):
    src, tgt = _domains(n_s=80, n_t=64)
    choices, states = [], []
    for t in (tgt, _shuffled(tgt)):
        job = AdaptJob("dasein", _sys(), _cfg(val_fraction=0.2), seeds=2, snr_target=[-10.0] * K, select=validator,
                       grid=parse_grid("lambda_uda=0,0.1,1"))
        res = run_job(job, src, t)
        rows = report(res, src, t)  # the reporting reads the labels; the choice must not depend on them
        choices.append([(c.seed, c.params["lambda_uda"]) for c in res.candidates if c.chosen])
        states.append([_params(c.system) for c in res.candidates])
        assert sum(r["chosen"] for r in rows) == 2
        assert all(validator in r["scores"] and "target_accuracy" in r for r in rows)
    assert choices[0] == choices[1]
    for a, b in zip(*states):
        assert torch.equal(a, b)
    assert not hasattr(UnlabeledSet(tgt), "y")


def test_presets_and_overrides():
    p = AdaptConfig.from_preset("paper")
    assert (p.lambda_uda, p.batch_size, p.epochs, p.steps_per_epoch, p.kd_direction) == (0.1, 16, 100, "source", "paper")
    d = AdaptConfig.from_preset("dsan", batch_size=8, lambda_uda=None)
    assert (d.lambda_uda, d.batch_size, d.epochs, d.steps_per_epoch, d.val_fraction) == (0.5, 8, 30, "max", 0.0)
    assert set(PRESETS) == {"paper", "dsan"}
    assert Schedule(epochs=1, batch_size=32, steps_per_epoch="max").steps(100, 1000) == 31
    assert Schedule(epochs=1, batch_size=32, steps_per_epoch="source").steps(100, 1000) == 3


def test_evaluation_leaves_the_global_rng_alone():
    """Evaluation noise has its own generator (the CUDA-only bug: it used to reseed every device)."""
    src, tgt = _domains(n_s=32, n_t=32)
    res = run_job(AdaptJob("test-d", _sys(), _cfg(epochs=1)), src, tgt)
    torch.manual_seed(77)
    before = torch.random.get_rng_state()
    report(res, src, tgt)
    assert torch.equal(before, torch.random.get_rng_state())


def test_adapt_cli_writes_checkpoint_and_metrics(builtin_small, tmp_path):
    out = tmp_path / "run"
    r = runner.invoke(app, ["adapt", "--method", "dasein", "--data", str(builtin_small), "--source", "render",
                            "--target", "webcam", "--out", str(out), "--backbone", "resnet18", "--weights", "none",
                            "--adapt-epochs", "2", "--finetune-epochs", "1", "--seeds", "2", "--snr-target", "-10",
                            "--cr", "0.25", "--select", "auto", "--grid", "lambda_uda=0,0.5", "--batch-size", "8",
                            "--lambda2", "0.4", "--eval-draws", "2"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    for key in ("method", "source", "target", "system", "snr_db_source", "snr_db_target", "settings", "select",
                "grid", "target_accuracy", "target_accuracy_std", "target_accuracy_per_seed", "source_accuracy",
                "wall_seconds", "candidates"):
        assert key in m, key
    assert m["snr_db_target"] == [-10.0] * 4 and m["snr_db_source"] == [5.0] * 4
    s = m["settings"]
    assert (s["batch_size"], s["lambda2"], s["eval_draws"], s["epochs"], s["steps_per_epoch"]) == (8, 0.4, 2, 2, "max")
    assert m["select"] == "im" and len(m["candidates"]) == 4 and sum(c["chosen"] for c in m["candidates"]) == 2
    assert all("im" in c["scores"] and 0 <= c["target_accuracy"] <= 1 for c in m["candidates"])
    hist = [c for c in m["candidates"] if c["chosen"]][0]["history"]
    assert len(hist) == 3 and all("loss" in h for h in hist) and "lmmd_estimate" in hist[-1]
    assert (out / "model.safetensors").is_file() and (out / "config.json").is_file()


def test_adapt_cli_preset_paper(builtin_small, tmp_path):
    out = tmp_path / "p"
    r = runner.invoke(app, ["adapt", "--method", "dasein-s1", "--preset", "paper", "--select", "none",
                            "--data", str(builtin_small), "--source", "render", "--target", "webcam", "--out", str(out),
                            "--backbone", "resnet18", "--weights", "none", "--adapt-epochs", "1"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["select"] is None and m["settings"]["lambda_uda"] == 0.1 and m["settings"]["batch_size"] == 16
    assert m["settings"]["kd_direction"] == "paper" and len(m["candidates"]) == 1


@pytest.mark.parametrize("args,needle", [
    (["--method", "nope"], "is not one of"),
    (["--snr-target", "abc"], "SNR"),
    (["--target", "mars"], "unknown domain"),
    (["--cr", "1.5"], "CR"),
    (["--seeds", "0"], "seeds"),
    (["--target", "render"], "same domain"),
    (["--select", "vibes"], "--select"),
    (["--grid", "lambda_uda"], "grid"),
    (["--grid", "color=1,2"], "grid entry"),
    (["--eval-draws", "0"], "eval draws"),
    (["--method", "dann", "--select", "im"], "--select"),
])
def test_adapt_cli_bad_input_is_one_line_exit_2(builtin_small, tmp_path, args, needle):
    base = {"--method": "dasein", "--data": str(builtin_small), "--source": "render", "--target": "webcam",
            "--out": str(tmp_path / "x"), "--backbone": "resnet18", "--weights": "none", "--adapt-epochs": "1"}
    for i in range(0, len(args), 2):
        base[args[i]] = args[i + 1]
    argv = ["adapt"] + [t for kv in base.items() for t in kv]
    r = runner.invoke(app, argv)
    assert r.exit_code == 2, r.output
    text = " ".join(r.output.split())  # rich wraps the one-line message at the terminal width
    assert text.startswith("error:") and text.count("error:") == 1 and needle in text, r.output
    assert "Traceback" not in r.output


@pytest.mark.parametrize("opt,value", [("--kd-direction", "sideways"), ("--preset", "fast"),
                                       ("--steps-per-epoch", "min")])
def test_adapt_cli_refuses_unknown_choices(builtin_small, tmp_path, opt, value):
    r = runner.invoke(app, ["adapt", "--source", "render", "--target", "webcam", opt, value])
    assert r.exit_code == 2 and value in r.output and "Traceback" not in r.output


def test_registry_has_the_methods():
    assert {"test-d", "dann", "dasein-s1", "dasein", "sc-da"} <= set(METHODS)


# --------------------------------------------------------------------------- ensemble teachers
def test_an_ensemble_teacher_is_the_log_of_its_members_mean_probabilities():
    """step2's ensemble prediction against a brute-force evaluation: per sample,
    log((1 / T) sum_j softmax(l_j))."""
    from edge_emulator.adapt.methods import ensemble_log_probs

    logits = torch.randn(3, 5, C, dtype=torch.float64) * 3
    out = ensemble_log_probs(logits)
    assert out.shape == (1, 5, C)
    for i in range(5):
        p = sum(torch.softmax(logits[j, i], 0) for j in range(3)) / 3
        assert torch.allclose(out[0, i].double(), torch.log(p), atol=1e-5)
    assert torch.allclose(out[0].exp().sum(-1), torch.ones(5), atol=1e-5)


def test_step2_with_an_ensemble_trains_one_student_from_its_first_teacher():
    from edge_emulator.adapt.methods import Member, step2

    src, tgt = _domains(n_s=48, n_t=40)
    res = run_job(AdaptJob("dasein-s1", _sys(), _cfg(), seeds=3, snr_target=[5.0] * K), src, tgt)
    teachers = [res.candidates[i].system for i in (1, 0, 2)]
    before = [copy.deepcopy(t.state_dict()) for t in teachers]
    mb = Member(_cfg(snr_target=[-10.0] * K), torch.arange(len(src)))
    students, hists = step2(teachers, src, tgt, [mb], [-10.0] * K, ensemble=True)
    assert len(students) == 1 and len(hists[0]) == 1 and students[0].cfg.snr_db == [-10.0] * K
    for t, b in zip(teachers, before):  # the teachers are frozen
        assert all(torch.equal(v, b[k]) for k, v in t.state_dict().items())
    # the student started from the first teacher (one epoch moves it a little, not to another one)
    d = [sum(float((students[0].state_dict()[k] - v).abs().sum()) for k, v in t.state_dict().items()
             if v.is_floating_point()) for t in teachers]
    assert d[0] == min(d), d
    with pytest.raises(ValueError, match="ensemble"):
        step2(teachers, src, tgt, [mb, mb], [-10.0] * K, ensemble=True)


def test_the_service_distils_its_uda_step1_models_as_one_ensemble():
    """adapt_system(ensemble=2): 2 seeds of every lambda_uda > 0 point of the grid teach (the
    source-only lambda 0 is not trained), the student starts from the best by the label-free
    validator, and kd_system takes the same list as its teacher."""
    from edge_emulator.adapter.dasein import adapt_system, ensemble_members, kd_system
    from edge_emulator.models import EdgeInferenceSystem

    src, tgt = _domains(n_s=48, n_t=40)
    system = EdgeInferenceSystem(_sys())
    over = {"epochs": 1, "finetune_epochs": 1, "batch_size": 16}
    new, hist = adapt_system(system, src, tgt.x, snr_target=[-5.0] * K, keep_teacher=True, ensemble=2, **over)
    teachers = hist["teacher"]
    assert hist["teacher_ensemble"] == len(teachers) == 6 and hist["candidates"] == 6
    assert new.cfg.snr_db == [-5.0] * K and all(t.cfg.snr_db == system.cfg.snr_db for t in teachers)
    assert [r["stage"] for r in hist["epochs"]] == ["s2"]
    kd, h2 = kd_system(teachers, src, tgt.x, snr_target=[-12.0] * K, **over)
    assert h2["teacher_ensemble"] == 6 and kd.cfg.snr_db == [-12.0] * K
    one, h1 = adapt_system(system, src, tgt.x, snr_target=[-5.0] * K, keep_teacher=True, **over)
    assert len(h1["teacher"]) == 1 and "teacher_ensemble" not in h1

    class C_:  # ensemble_members on stand-ins: lambda 0 out, best score first
        def __init__(self, lam, im):
            self.cfg, self.scores = _cfg(lambda_uda=lam), {"im": im}

    got = ensemble_members([C_(0.0, 9.0), C_(0.1, 1.0), C_(1.0, 2.0), C_(0.5, float("nan"))], "im")
    assert [c.cfg.lambda_uda for c in got] == [1.0, 0.1, 0.5]
    assert [c.cfg.lambda_uda for c in ensemble_members([C_(0.0, 1.0)], "im")] == [0.0]


def test_finetuned_candidates_train_alone_each_on_its_own_copy_of_the_backbone():
    """Under --finetune-backbone every candidate is its own group, and each group gets a fresh copy
    of the pretrained backbone (the next candidate must not start from the previous one's weights)."""
    from types import SimpleNamespace

    from edge_emulator.adapt.job import _groups, _own_backbone

    def cand(ft):
        return SimpleNamespace(cfg=SimpleNamespace(finetune_backbone=ft))

    key = lambda c: ("same schedule",)  # noqa: E731
    assert [len(g) for g in _groups([cand(False)] * 3, key)] == [3]
    ft = [cand(True) for _ in range(3)]
    groups = _groups(ft, key)
    assert [len(g) for g in groups] == [1, 1, 1]
    backbone = torch.nn.Linear(2, 2)
    ctx = {"extractor": backbone, "out": "x"}
    copies = [_own_backbone(ctx, g)["extractor"] for g in groups]
    assert all(c is not backbone for c in copies) and len({id(c) for c in copies}) == 3
    assert all(torch.equal(c.weight, backbone.weight) for c in copies)
    assert _own_backbone(ctx, [cand(False)]) is ctx
