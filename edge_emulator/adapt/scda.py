"""SC-DA, the GAN baseline of the paper's reference [a28] (Sec. IV-A3, benchmark 2).

"The semantic coding network is first trained with the source domain dataset. Then, it trains
GAN-based DNNs to transform the target dataset into the form of the source domain dataset.
After transformation, the target domain data is fed into the trained source domain semantic
encoding network for subsequent classification."

What this module does, compact and on the CPU:

1. An unpaired image-to-image GAN, CycleGAN-style (Zhu et al. 2017): generator ``G`` maps
   target images to the source style, ``F`` maps source to target, discriminators ``D_S`` (real
   source vs ``G(t)``) and ``D_T`` (real target vs ``F(s)``). Losses (LSGAN, lambda_cyc = 10,
   lambda_id = 0.5)::

       L_G = (D_S(G(t)) - 1)^2 + (D_T(F(s)) - 1)^2
             + lambda_cyc * (|F(G(t)) - t|_1 + |G(F(s)) - s|_1)
             + lambda_cyc * lambda_id * (|G(s) - s|_1 + |F(t) - t|_1)
       L_D = 0.5 * [(D(real) - 1)^2 + D(fake)^2]        (fakes from a 50-image history pool)

   Generators: fully convolutional ResNet (7x7 stem, ``n_down`` stride-2 downsamplings,
   ``n_blocks`` residual blocks, transposed convs back up, 7x7 out, tanh), instance norm, 16
   base channels (32 costs 3x as much to apply to every target scene on the CPU).
   ``residual=True`` (an option, not the default) makes G predict a change of its input,
   ``y = tanh(atanh(x) + h(x))`` with ``h`` starting at 0, i.e. G starts as the identity. On PACS
   photo -> art_painting with the default budget it stays there (mean |G(t) - t| under 0.1 grey
   level, SC-DA accuracy equal to Test-d's: the L1 cycle / identity terms pin it), so the default
   is the plain CycleGAN generator, which after the same budget does change the images (about 33
   grey levels: desaturated, photo-like, blurred, with checkerboard artefacts).
   Discriminators: 70x70 PatchGAN (3 stride-2 layers). Adam 2e-4, betas (0.5, 0.999), constant
   then linearly decayed to 0 over the second half of the ``gan_iters`` iterations. Training
   samples are random ``crop`` x ``crop`` crops (with horizontal flips) of the images resized
   to ``load_size`` (default 224, the scene size: G is trained at the scale it is applied at);
   no label of either domain is used.
2. Every target scene (224 x 224) goes through ``G`` at full size, is split into the K device
   views and passes the *unchanged* source system: the frozen E_SRE (the source model's
   backbone and weights), the source model's compressors, the channel and the decoder.

The translated features are cached like the plain ones (keyed by the data, the backbone, the
GAN hyper-parameters, the seed and the budget), so the analog and digital rows of a table,
which share the GAN, train it once.

Everything is seeded: the networks' init and every random crop come from ``seed``; on the same
machine and thread count two runs give the same generator and the same accuracy.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..config import parse_snr
from ..cache import FeatureCache, FeatureSet, cache_key, select_samples
from ..models.extractor import preprocess
from ..scenes import image_to_scene
from ..views import split_views
from . import register

log = logging.getLogger(__name__)

METHOD = "sc-da"
SCDA_LAYOUT = "scda/1"
DEFAULT_GAN_ITERS = 300


# ----------------------------------------------------------------------------- networks
class ResidualBlock(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.ReflectionPad2d(1), nn.Conv2d(c, c, 3), nn.InstanceNorm2d(c), nn.ReLU(inplace=True),
            nn.ReflectionPad2d(1), nn.Conv2d(c, c, 3), nn.InstanceNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class ResnetGenerator(nn.Module):
    """Fully convolutional image-to-image generator, [B, 3, H, W] in [-1, 1] -> same shape.

    7x7 stem, ``n_down`` stride-2 convs, ``n_blocks`` residual blocks, ``n_down`` transposed
    stride-2 convs (CycleGAN's layout; ``up="nearest"`` uses nearest upsampling + 3x3 conv instead,
    4x the multiply-adds of those layers), 7x7 output conv: ``y = tanh(h(x))`` (plain CycleGAN).
    With ``residual`` the network predicts a change of the input in logit space,
    ``y = tanh(atanh(x) + h(x))``, and its last conv starts at zero (``reset_output``), so an
    untrained generator is the identity (a global skip as in SimGAN / PixelDA refiners).
    Any H, W works: sides that are not
    multiples of ``2**n_down`` are reflection-padded and the output cropped back.
    """

    def __init__(self, base: int = 16, n_down: int = 2, n_blocks: int = 3, residual: bool = False,
                 up: str = "transpose") -> None:
        super().__init__()
        if up not in ("transpose", "nearest"):
            raise ValueError(f"unknown upsampling {up!r}; choose transpose or nearest")
        self.n_down, self.residual = n_down, residual
        layers: list[nn.Module] = [nn.ReflectionPad2d(3), nn.Conv2d(3, base, 7), nn.InstanceNorm2d(base),
                                   nn.ReLU(inplace=True)]
        c = base
        for _ in range(n_down):
            layers += [nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.InstanceNorm2d(2 * c), nn.ReLU(inplace=True)]
            c *= 2
        layers += [ResidualBlock(c) for _ in range(n_blocks)]
        for _ in range(n_down):
            if up == "transpose":
                layers += [nn.ConvTranspose2d(c, c // 2, 3, stride=2, padding=1, output_padding=1)]
            else:
                layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c, c // 2, 3, padding=1)]
            layers += [nn.InstanceNorm2d(c // 2), nn.ReLU(inplace=True)]
            c //= 2
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(c, 3, 7)]
        self.net = nn.Sequential(*layers)

    def reset_output(self) -> None:
        """Zero the last conv: with ``residual`` the generator is then exactly the identity."""
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        m = 2 ** self.n_down
        ph, pw = (-h) % m, (-w) % m
        xp = F.pad(x, (0, pw, 0, ph), mode="reflect") if ph or pw else x
        d = self.net(xp)[..., :h, :w]
        if self.residual:
            return torch.tanh(torch.atanh(x.clamp(-0.999, 0.999)) + d)
        return torch.tanh(d)


class PatchDiscriminator(nn.Module):
    """PatchGAN: a map of real/fake scores, one per overlapping 70x70 patch (n_layers = 3)."""

    def __init__(self, base: int = 32, n_layers: int = 3) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(3, base, 4, stride=2, padding=1), nn.LeakyReLU(0.2, inplace=True)]
        c = base
        for i in range(1, n_layers + 1):
            stride = 2 if i < n_layers else 1
            layers += [nn.Conv2d(c, min(2 * c, 8 * base), 4, stride=stride, padding=1),
                       nn.InstanceNorm2d(min(2 * c, 8 * base)), nn.LeakyReLU(0.2, inplace=True)]
            c = min(2 * c, 8 * base)
        layers += [nn.Conv2d(c, 1, 4, stride=1, padding=1)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def _init_weights(m: nn.Module) -> None:
    # CycleGAN's "normal" init: N(0, 0.02) for convs, zero bias.
    if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
        nn.init.normal_(m.weight, 0.0, 0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


# ----------------------------------------------------------------------------- config
@dataclass
class GanConfig:
    """Hyper-parameters of the SC-DA GAN (all of them are part of the cache key)."""

    gan_iters: int = DEFAULT_GAN_ITERS
    batch_size: int = 4
    load_size: int = 224  # images are resized to this side for training: the scene size, so that G
    crop: int = 64  # learns on random crops at the scale it is applied at (full 224 scenes)
    base: int = 16  # generator channels after the stem
    n_down: int = 2
    n_blocks: int = 3
    residual: bool = False  # True: G starts as the identity and learns a change of its input
    up: str = "transpose"
    d_base: int = 32
    d_layers: int = 3  # 3: 70x70 patches; the crop must be >= 2**(d_layers + 1) + 8 or so
    lr: float = 2e-4
    beta1: float = 0.5
    lambda_cyc: float = 10.0
    lambda_id: float = 0.5
    pool_size: int = 50
    max_images: int | None = None  # per domain, for GAN training only (None: all)

    def validate(self) -> None:
        if self.gan_iters < 1:
            raise ValueError(f"gan_iters must be >= 1, got {self.gan_iters}")
        if self.crop > self.load_size:
            raise ValueError(f"GAN crop {self.crop} exceeds load size {self.load_size}")
        if self.crop % (2 ** self.n_down):
            raise ValueError(f"GAN crop {self.crop} must be a multiple of {2 ** self.n_down}")
        if self.crop < 2 ** (self.d_layers + 1) + 8:
            raise ValueError(f"GAN crop {self.crop} is too small for a {self.d_layers}-layer PatchGAN")
        if self.batch_size < 1:
            raise ValueError(f"GAN batch size must be >= 1, got {self.batch_size}")


class ImagePool:
    """History of generated images (Shrivastava et al.): D sees old fakes half of the time."""

    def __init__(self, size: int, generator: torch.Generator) -> None:
        self.size, self.gen, self.items = size, generator, []

    def query(self, images: torch.Tensor) -> torch.Tensor:
        if self.size == 0:
            return images
        out = []
        for img in images.detach():
            if len(self.items) < self.size:
                self.items.append(img)
                out.append(img)
            elif float(torch.rand((), generator=self.gen)) < 0.5:
                j = int(torch.randint(len(self.items), (), generator=self.gen))
                out.append(self.items[j].clone())
                self.items[j] = img
            else:
                out.append(img)
        return torch.stack(out)


# ----------------------------------------------------------------------------- data
def to_unit(images: torch.Tensor) -> torch.Tensor:
    """uint8 [.., 3, H, W] -> float in [-1, 1]."""
    return images.float() / 127.5 - 1.0


def from_unit(x: torch.Tensor) -> torch.Tensor:
    """[-1, 1] float -> uint8."""
    return ((x.clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)


def load_images(samples: Sequence[tuple[Path, int]], size: int, max_images: int | None = None,
                seed: int = 0) -> torch.Tensor:
    """uint8 [N, 3, size, size] of the readable images (a seeded subset of max_images when set)."""
    from ..data import load_rgb

    paths = [p for p, _ in samples]
    if max_images and len(paths) > max_images:
        g = torch.Generator().manual_seed(seed)
        paths = [paths[i] for i in sorted(torch.randperm(len(paths), generator=g)[:max_images].tolist())]
    out = []
    for p in paths:
        img = load_rgb(Path(p))
        if img is not None:
            out.append(image_to_scene(img, size))
    if not out:
        raise ValueError("no readable image for GAN training")
    return torch.stack(out)


def random_crops(images: torch.Tensor, n: int, crop: int, gen: torch.Generator) -> torch.Tensor:
    """n random crops (with random horizontal flips) of a uint8 image stack, as [-1, 1] floats."""
    N, _, H, W = images.shape
    idx = torch.randint(N, (n,), generator=gen)
    ys = torch.randint(H - crop + 1, (n,), generator=gen)
    xs = torch.randint(W - crop + 1, (n,), generator=gen)
    flips = torch.rand(n, generator=gen) < 0.5
    out = []
    for i, y, x, f in zip(idx.tolist(), ys.tolist(), xs.tolist(), flips.tolist()):
        c = images[i, :, y : y + crop, x : x + crop]
        out.append(c.flip(-1) if f else c)
    return to_unit(torch.stack(out))


# ----------------------------------------------------------------------------- training
def _lsgan(pred: torch.Tensor, real: bool) -> torch.Tensor:
    return F.mse_loss(pred, torch.ones_like(pred) if real else torch.zeros_like(pred))


def make_generator(cfg: GanConfig) -> ResnetGenerator:
    return ResnetGenerator(cfg.base, cfg.n_down, cfg.n_blocks, cfg.residual, cfg.up)


def build_gan(cfg: GanConfig, seed: int) -> dict[str, nn.Module]:
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    nets = {
        "G": make_generator(cfg),  # target -> source
        "F": make_generator(cfg),  # source -> target
        "D_S": PatchDiscriminator(cfg.d_base, cfg.d_layers),
        "D_T": PatchDiscriminator(cfg.d_base, cfg.d_layers),
    }
    for m in nets.values():
        m.apply(_init_weights)
    if cfg.residual:
        nets["G"].reset_output(), nets["F"].reset_output()
    torch.random.set_rng_state(gen_state)
    return nets


def train_gan(source_images: torch.Tensor, target_images: torch.Tensor, cfg: GanConfig, *, seed: int = 0,
              device: str = "cpu", log_every: int = 50,
              on_iter: Callable[[int, dict], None] | None = None) -> tuple[ResnetGenerator, list[dict]]:
    """Train the CycleGAN pair on unlabeled uint8 image stacks; returns (G: target -> source, history)."""
    cfg.validate()
    nets = build_gan(cfg, seed)
    for m in nets.values():
        m.to(device).train()
    G, Fn, D_S, D_T = nets["G"], nets["F"], nets["D_S"], nets["D_T"]
    betas = (cfg.beta1, 0.999)
    opt_g = torch.optim.Adam(list(G.parameters()) + list(Fn.parameters()), lr=cfg.lr, betas=betas)
    opt_d = torch.optim.Adam(list(D_S.parameters()) + list(D_T.parameters()), lr=cfg.lr, betas=betas)
    gen = torch.Generator().manual_seed(seed + 1)
    pool_s, pool_t = ImagePool(cfg.pool_size, gen), ImagePool(cfg.pool_size, gen)
    decay_from = cfg.gan_iters // 2
    history: list[dict] = []
    run = {"g_adv": 0.0, "cyc": 0.0, "idt": 0.0, "d": 0.0}
    t0 = time.perf_counter()
    for it in range(cfg.gan_iters):
        if it >= decay_from:  # linear decay to 0 over the second half (CycleGAN)
            lr = cfg.lr * (1.0 - (it - decay_from) / max(1, cfg.gan_iters - decay_from))
            for opt in (opt_g, opt_d):
                for g in opt.param_groups:
                    g["lr"] = lr
        s = random_crops(source_images, cfg.batch_size, cfg.crop, gen).to(device)
        t = random_crops(target_images, cfg.batch_size, cfg.crop, gen).to(device)

        # generators
        for p in list(D_S.parameters()) + list(D_T.parameters()):
            p.requires_grad_(False)
        fake_s, fake_t = G(t), Fn(s)
        g_adv = _lsgan(D_S(fake_s), True) + _lsgan(D_T(fake_t), True)
        cyc = F.l1_loss(Fn(fake_s), t) + F.l1_loss(G(fake_t), s)
        loss_g = g_adv + cfg.lambda_cyc * cyc
        idt = torch.zeros((), device=device)
        if cfg.lambda_id > 0:
            idt = F.l1_loss(G(s), s) + F.l1_loss(Fn(t), t)
            loss_g = loss_g + cfg.lambda_cyc * cfg.lambda_id * idt
        opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        opt_g.step()

        # discriminators
        for p in list(D_S.parameters()) + list(D_T.parameters()):
            p.requires_grad_(True)
        ps, pt = pool_s.query(fake_s), pool_t.query(fake_t)
        loss_d = 0.5 * (_lsgan(D_S(s), True) + _lsgan(D_S(ps), False)) \
            + 0.5 * (_lsgan(D_T(t), True) + _lsgan(D_T(pt), False))
        opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        opt_d.step()

        for k, v in (("g_adv", g_adv), ("cyc", cyc), ("idt", idt), ("d", loss_d)):
            run[k] += float(v.detach())
        if (it + 1) % log_every == 0 or it + 1 == cfg.gan_iters:
            n = (it % log_every) + 1
            row = {"iter": it + 1, **{k: v / n for k, v in run.items()}, "seconds": time.perf_counter() - t0}
            history.append(row)
            run = {k: 0.0 for k in run}
            if on_iter:
                on_iter(it + 1, row)
    G.eval()
    return G, history


# ----------------------------------------------------------------------------- translation
@torch.inference_mode()
def translate(generator: nn.Module, scenes: torch.Tensor, device: str = "cpu") -> torch.Tensor:
    """uint8 scenes [B, 3, S, S] -> translated uint8 scenes (same shape)."""
    return from_unit(generator.eval()(to_unit(scenes).to(device))).cpu()


@torch.inference_mode()
def extract_translated_features(samples: Sequence[tuple[Path, int]], generator: nn.Module, extractor: nn.Module, *,
                                domain: str, classes: list[str], num_views: int = 4, image_size: int = 224,
                                view_size: int = 150, batch_size: int = 8, device: str = "cpu",
                                progress: Callable[[int, int], None] | None = None) -> tuple[FeatureSet, dict]:
    """Like cache.extract_features, with G applied to every full scene before the view split.

    Returns the FeatureSet (features of the translated views) and
    ``{"translate_seconds", "extract_seconds", "mean_abs_change"}``: image loading counts as
    translation; ``mean_abs_change`` is the mean |G(t) - t| in grey levels (0..255), a label-free
    measure of how much the GAN changes the target images.
    """
    from ..data import load_rgb

    generator = generator.to(device).eval()
    extractor = extractor.to(device).eval()
    feats, labels, paths, skipped = [], [], [], 0
    t_tr = t_ex = change = 0.0
    pixels = 0
    pend_s, pend_y, pend_p = [], [], []

    def flush() -> None:
        nonlocal t_tr, t_ex
        nonlocal change, pixels
        t0 = time.perf_counter()
        orig = torch.stack(pend_s)
        scenes = translate(generator, orig, device)
        t1 = time.perf_counter()
        change += float((scenes.float() - orig.float()).abs().sum())
        pixels += orig.numel()
        views = split_views(scenes, num_views, view_size)  # [B, K, 3, v, v]
        b = views.shape[0]
        f = extractor(preprocess(views.flatten(0, 1).to(device))).view(b, num_views, -1)
        feats.append(f.float().cpu())
        t_ex += time.perf_counter() - t1
        t_tr += t1 - t0
        labels.extend(pend_y), paths.extend(str(p) for p in pend_p)
        pend_s.clear(), pend_y.clear(), pend_p.clear()

    for i, (path, y) in enumerate(samples):
        t0 = time.perf_counter()
        img = load_rgb(Path(path))
        t_tr += time.perf_counter() - t0
        if img is None:
            skipped += 1
        else:
            pend_s.append(image_to_scene(img, image_size)), pend_y.append(y), pend_p.append(path)
            if len(pend_s) >= batch_size:
                flush()
        if progress:
            progress(i + 1, len(samples))
    if pend_s:
        flush()
    if not feats:
        raise ValueError(f"domain {domain!r}: no readable image")
    fs = FeatureSet(torch.cat(feats), torch.tensor(labels, dtype=torch.long), domain, list(classes), paths, skipped,
                    t_tr + t_ex)
    return fs, {"translate_seconds": t_tr, "extract_seconds": t_ex, "mean_abs_change": change / max(pixels, 1)}


def save_samples_png(path: Path, target_scenes: torch.Tensor, translated: torch.Tensor,
                     source_scenes: torch.Tensor | None = None, thumb: int = 112) -> Path:
    """Grid: row 1 target images, row 2 their translations G(t), row 3 (optional) source examples."""
    from PIL import Image, ImageDraw

    rows = [("target", target_scenes), ("G(target)", translated)]
    if source_scenes is not None and len(source_scenes):
        rows.append(("source", source_scenes))
    n = max(len(r[1]) for r in rows)
    label_w, pad = 72, 4
    canvas = Image.new("RGB", (label_w + n * (thumb + pad) + pad, len(rows) * (thumb + pad) + pad), "white")
    draw = ImageDraw.Draw(canvas)
    for r, (name, imgs) in enumerate(rows):
        y = pad + r * (thumb + pad)
        draw.text((4, y + thumb // 2 - 6), name, fill="black")
        for c, img in enumerate(imgs):
            pil = Image.fromarray(img.permute(1, 2, 0).numpy()).resize((thumb, thumb), Image.BILINEAR)
            canvas.paste(pil, (label_w + pad + c * (thumb + pad), y))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path


# ----------------------------------------------------------------------------- cache
def _scda_key(folder, source: str, target: str, target_samples, source_samples, *, backbone: str, weights_id: str,
              image_size: int, view_size: int, num_views: int, max_per_class: int | None, gan: GanConfig,
              seed: int) -> tuple[str, dict]:
    _, tdesc = cache_key(folder.root, target, list(target_samples), backbone=backbone, weights_id=weights_id,
                         image_size=image_size, view_size=view_size, num_views=num_views, max_per_class=max_per_class)
    _, sdesc = cache_key(folder.root, source, list(source_samples), backbone="-", weights_id="-",
                         image_size=gan.load_size, view_size=gan.crop, num_views=1, max_per_class=max_per_class)
    desc = {"scda_layout": SCDA_LAYOUT, "target": tdesc, "source_domain": source, "source_files": sdesc["files"],
            "gan": asdict(gan), "seed": seed, "torch": torch.__version__}
    key = hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:20]
    return key, desc


# ----------------------------------------------------------------------------- the method
def scda_features(folder, source: str, target: str, extractor, *, num_devices: int = 4, view_size: int = 150,
                  image_size: int = 224, seed: int = 0, gan: GanConfig | None = None,
                  max_per_class: int | None = None, device: str = "cpu", cache_dir: Path | None = None,
                  use_cache: bool = True, out_dir: Path | None = None, num_samples: int = 6, log_every: int = 50,
                  on_iter: Callable[[int, dict], None] | None = None,
                  progress: Callable[[int, int], None] | None = None) -> tuple[FeatureSet, dict[str, Any]]:
    """Train the GAN on the two domains' images (no labels) and return the features of the translated
    target scenes, [N_t, K, a_in], with the timings and the GAN's loss history.

    ``extractor`` is a ``pipeline.Extractor`` (module, backbone and weights identity). With
    ``use_cache`` the translated features and the generator are stored in the feature cache
    (``cache_dir`` or the default one) and reused by an identical call. With ``out_dir`` the
    generator (``scda-G.safetensors``) and a sample grid (``scda-samples.png``) are written there.
    """
    gan = copy.deepcopy(gan) if gan is not None else GanConfig()
    gan.validate()
    t_samples = select_samples(folder.samples(target), max_per_class)
    s_samples = select_samples(folder.samples(source), max_per_class)
    cache = FeatureCache(cache_dir)
    key, desc = _scda_key(folder, source, target, t_samples, s_samples, backbone=extractor.backbone,
                          weights_id=extractor.identity, image_size=image_size, view_size=view_size,
                          num_views=num_devices, max_per_class=max_per_class, gan=gan, seed=seed)
    cache_domain = f"{target}-scda-{source}"
    stem = cache.root / f"{cache_domain}-{extractor.backbone}-{key}"
    g_path = stem.with_name(stem.name + ".G.safetensors")
    fs, timings, history, from_cache, G = None, {}, [], False, None
    if use_cache and g_path.exists():
        fs = cache.load(key, cache_domain, extractor.backbone)
        if fs is not None:
            from safetensors.torch import load_file

            meta = json.loads(stem.with_name(stem.name + ".json").read_text())
            timings, history = meta.get("scda_timings", {}), meta.get("gan_history", [])
            G = make_generator(gan)
            G.load_state_dict(load_file(str(g_path)))
            from_cache = True
            log.info("sc-da %s->%s: translated features from the cache (%s)", target, source, key)
    if fs is None:
        t0 = time.perf_counter()
        src_imgs = load_images(s_samples, gan.load_size, gan.max_images, seed)
        tgt_imgs = load_images(t_samples, gan.load_size, gan.max_images, seed)
        load_s = time.perf_counter() - t0
        G, history = train_gan(src_imgs, tgt_imgs, gan, seed=seed, device=device, log_every=log_every,
                               on_iter=on_iter)
        gan_s = time.perf_counter() - t0
        del src_imgs, tgt_imgs
        fs, tt = extract_translated_features(t_samples, G, extractor.module, domain=target, classes=folder.classes,
                                             num_views=num_devices, image_size=image_size, view_size=view_size,
                                             device=device, progress=progress)
        timings = {"gan_seconds": gan_s, "gan_load_seconds": load_s, **tt}
        # float16, as the cache stores them: a cached and a fresh call (and Test-d's cached
        # features) give the same numbers
        fs.x = fs.x.half().float()
        fs.paths = [os.path.relpath(p, Path(folder.root).resolve()) for p in fs.paths]
        if use_cache:
            from safetensors.torch import save_file

            fs.domain = cache_domain
            cache.store(key, {**desc, "scda_timings": timings, "gan_history": history}, fs, extractor.backbone)
            save_file({k: v.detach().cpu().contiguous() for k, v in G.state_dict().items()}, str(g_path))
    fs.domain = target
    info: dict[str, Any] = {
        "gan_seconds": timings.get("gan_seconds", 0.0), "gan_load_seconds": timings.get("gan_load_seconds", 0.0),
        "translate_seconds": timings.get("translate_seconds", 0.0),
        "extract_seconds": timings.get("extract_seconds", 0.0),
        "mean_abs_change": timings.get("mean_abs_change"), "from_cache": from_cache, "cache_key": key,
        "gan": asdict(gan), "gan_history": history, "n_target": len(fs), "skipped": fs.skipped,
    }
    if out_dir is not None:
        from safetensors.torch import save_file

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in G.state_dict().items()},
                  str(out_dir / "scda-G.safetensors"))
        g = torch.Generator().manual_seed(seed)
        pick = sorted(torch.randperm(len(t_samples), generator=g)[:num_samples].tolist())
        spick = sorted(torch.randperm(len(s_samples), generator=g)[:num_samples].tolist())
        tgt = load_images([t_samples[i] for i in pick], image_size)
        src = load_images([s_samples[i] for i in spick], image_size)
        info["samples_png"] = str(save_samples_png(out_dir / "scda-samples.png", tgt, translate(G, tgt, device), src))
    return fs, info


def module_identity(module: nn.Module) -> str:
    """A content hash of a module's weights (the cache identity of an extractor passed as a bare module)."""
    h = hashlib.sha256()
    for k, v in module.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return "sha:" + h.hexdigest()[:16]


def _gan_from(gan: GanConfig | dict | None, gan_iters: int | None) -> GanConfig:
    g = GanConfig(**gan) if isinstance(gan, dict) else copy.deepcopy(gan) if gan is not None else GanConfig()
    if gan_iters is not None:
        g.gan_iters = int(gan_iters)
    g.validate()
    return g


def _snr_list(snr_db_target, cfg) -> list[float]:
    if snr_db_target is None:
        return list(cfg.snr_db)
    return parse_snr(snr_db_target if isinstance(snr_db_target, (str, int, float)) else list(snr_db_target),
                     cfg.num_devices)


@torch.no_grad()
def classify(source_system, features: FeatureSet, snr_db: Sequence[float], seed: int) -> torch.Tensor:
    """Logits [N, C] of a deep copy of the source system (links at ``snr_db``) on cached features."""
    from ..training.loop import predict

    system = copy.deepcopy(source_system).cpu()
    system.extractor = None
    logits, _ = predict(system, features, device="cpu", generator=torch.Generator().manual_seed(int(seed)),
                        snr_db=list(snr_db))
    return logits


def run_scda(folder, source: str, target: str, source_system, extractor, *, seed: int = 0,
             gan_iters: int = DEFAULT_GAN_ITERS, image_size: int | None = None, max_per_class: int | None = None,
             device: str = "cpu", snr_db_target: float | Sequence[float] | None = None,
             gan: GanConfig | dict | None = None, out_dir: Path | None = None, cache_dir: Path | None = None,
             use_cache: bool = True, target_features: FeatureSet | None = None, num_samples: int = 6,
             log_every: int = 50, on_iter: Callable[[int, dict], None] | None = None,
             progress: Callable[[int, int], None] | None = None, gan_seed: int | None = None) -> dict[str, Any]:
    """SC-DA on one transfer task with an already trained source system; returns the target accuracy.

    Parameters
    ----------
    folder: a ``MultiDomainImageFolder``; ``source`` / ``target`` are two of its domains.
    source_system: the trained source ``EdgeInferenceSystem``; its compressors, channel and decoder
        are used as they are (on a deep copy; the caller's system is not modified).
    extractor: ``pipeline.Extractor`` of the source model's backbone (same backbone and weights).
    seed: GAN init and crops (unless ``gan_seed``), and the channel noise of the evaluation.
    gan_iters: the GAN's training budget (iterations of ``gan.batch_size`` crops per domain).
    image_size: the scene side (default: the system's, 224); views are cut as the system cuts them.
    snr_db_target: evaluate at this SNR (one value or one per device; default: the system's own).
    gan: the other GAN hyper-parameters (a ``GanConfig`` or a dict of its fields).
    target_features: the untranslated target features (optional): the result then also holds the
        Test-d accuracy of the same system, for comparison.

    Returns ``target_accuracy`` (fraction 0..1), ``gan_seconds``, ``translate_seconds``,
    ``extract_seconds``, ``seconds`` (the whole call), ``n_target``, ``samples_png`` (with
    ``out_dir``), ``gan_history``, ``gan``, ``from_cache``, ``predictions`` and, with
    ``target_features``, ``test_d_accuracy``. Target labels serve only to compute the accuracies.
    """
    t_all = time.perf_counter()
    g = _gan_from(gan, gan_iters)
    cfg = source_system.cfg
    if extractor.backbone != cfg.backbone:
        raise ValueError(f"extractor {extractor.backbone} differs from the source model's backbone {cfg.backbone}")
    if cfg.classes and list(folder.classes) != list(cfg.classes):
        raise ValueError(f"dataset classes {folder.classes} differ from the source model's {cfg.classes}")
    fs, info = scda_features(folder, source, target, extractor, num_devices=cfg.num_devices, view_size=cfg.view_size,
                             image_size=image_size or cfg.image_size, seed=seed if gan_seed is None else gan_seed,
                             gan=g, max_per_class=max_per_class, device=device,
                             cache_dir=cache_dir, use_cache=use_cache, out_dir=out_dir, num_samples=num_samples,
                             log_every=log_every, on_iter=on_iter, progress=progress)
    snr = _snr_list(snr_db_target, cfg)
    logits = classify(source_system, fs, snr, seed)
    pred = logits.argmax(1)
    result: dict[str, Any] = {"method": METHOD, "source": source, "target": target,
                              "target_accuracy": float((pred == fs.y).float().mean()), "snr_db_target": snr,
                              "seed": seed, **info, "predictions": pred.tolist()}
    if target_features is not None:
        lt = classify(source_system, target_features, snr, seed)
        result["test_d_accuracy"] = float((lt.argmax(1) == target_features.y).float().mean())
    result["seconds"] = time.perf_counter() - t_all
    return result


# ----------------------------------------------------------------------------- registry entry
@register(METHOD)
def sc_da(system_cfg, source, target, members, *, context=None):
    """The ``sc-da`` method for the adaptation job (see ``edge_emulator.adapt``).

    1. The source systems are trained as ``test-d`` trains them (same seeds, same initial weights).
    2. The GAN learns target -> source on the images of ``context["folder"]`` (domains
       ``context["source_domain"]`` / ``context["target_domain"]``; no labels).
    3. The translated target scenes go through the frozen backbone and each source system at the
       target SNR; their logits are returned as ``history["target_logits"]``.

    ``cfg.extra`` may hold ``gan_iters`` (default :data:`DEFAULT_GAN_ITERS`), ``gan`` (a dict of
    :class:`GanConfig` fields) and ``gan_seed``: one GAN seed for every ``--seeds`` run, so that
    N seeds train one GAN per task (from the cache) and vary only the source system and the
    noise; the spread over seeds then leaves the GAN's own variance out. Default: each seed.
    ``context`` may hold ``extractor`` (the ``pipeline.Extractor`` of the cached features;
    otherwise one is built from the system config), ``cache_dir``, ``max_per_class`` and ``out``
    (where the sample grid and the generator go).
    """
    from ..pipeline import make_extractor
    from .methods import test_d

    ctx = context or {}
    folder = ctx.get("folder")
    if folder is None and ctx.get("data") is not None:
        from ..pipeline import open_dataset

        folder = open_dataset(ctx["data"])
    if folder is None or not ctx.get("source_domain") or not ctx.get("target_domain"):
        raise ValueError("sc-da needs the dataset images: context['folder'] (or ['data']), ['source_domain'] "
                         "and ['target_domain']")
    if getattr(source, "kind", "features") != "features":
        raise ValueError("sc-da works on cached features (no --finetune-backbone)")
    trained = test_d(system_cfg, source, target, members, context=ctx)
    ex = ctx.get("extractor") or make_extractor(system_cfg.backbone, system_cfg.weights,
                                                 seed=ctx.get("extractor_seed", members[0].cfg.seed))
    root = Path(folder.root).resolve()

    def rel(p) -> str:
        return os.path.relpath(p, root) if Path(p).is_absolute() else str(p)

    out = []
    for mb, (system, hist) in zip(members, trained):
        cfg = mb.cfg
        extra = getattr(cfg, "extra", None) or {}
        g = _gan_from(extra.get("gan"), extra.get("gan_iters", DEFAULT_GAN_ITERS))
        fs, info = scda_features(folder, ctx["source_domain"], ctx["target_domain"], ex,
                                 num_devices=system_cfg.num_devices, view_size=system_cfg.view_size,
                                 image_size=system_cfg.image_size, seed=extra.get("gan_seed", cfg.seed), gan=g,
                                 max_per_class=ctx.get("max_per_class"), device=cfg.device,
                                 cache_dir=ctx.get("cache_dir"), use_cache=True, out_dir=ctx.get("out"))
        # The job scores history["target_logits"] against its own target set: same scenes, same order.
        t_paths = [rel(p) for p in (getattr(target, "paths", None) or [])] if target is not None else []
        if (target is not None and len(target) != len(fs)) or (t_paths and t_paths != [rel(p) for p in fs.paths]):
            raise ValueError(f"sc-da: the translated target ({len(fs)} scenes) does not line up with the target set "
                             f"({len(target)} scenes); use the same max_per_class")
        snr = _snr_list(cfg.snr_target, system_cfg)
        logits = classify(system, fs, snr, cfg.seed)
        system.eval()
        out.append((system, {**hist, "target_logits": logits, "scda": info}))
    return out
