"""Training of the segmenter on rendered frames (`harvest train-seg`), with checkpoints and curves.

Data (`--data`, repeated): `synthetic:DIR` (a rendered dataset with train/ and val/ splits,
harvest dataset) and `real:DIR[:FORMAT]` (labelled photos, controller.photos; the photos that
`controller.photos.split_of` puts in "val" are held out for validation and never trained on).
Each batch draws `real_share` of its samples from the photos, the rest from the rendered sets.
`--init CKPT` starts from another run's weights (e.g. a synthetic-only run, for the fine-tune).

Run layout (`--run DIR`, default runs/segmenter):
  last.pt     model, optimiser, scheduler, epoch, RNG state (resume with --resume)
  best.pt     the model with the best mIoU on the rendered validation frames so far
  metrics.csv one row per epoch (`steps_per_epoch` steps): loss, validation metrics per set, wall time
  curves.png  plot of metrics.csv
  args.json   the arguments of the run
Rendered frames are cached at the working size (`<split>/cache-v2-WxH.npz`).
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch as th
from torch.nn import functional as F

from controller.classes import CLASS_TOMATO, RIPENESS, RIPENESS_OF
from controller.segmentation import (
    CLASSES,
    DEPTH_CLIP,
    DEPTH_MEAN,
    DEPTH_STD,
    INPUT_HEIGHT,
    INPUT_WIDTH,
    MEAN,
    STD,
    confusion,
    seg_metrics,
    working_size,
)
from sim.csvlog import append_row
from sim.dataset import read_index
from sim.run_args import SegArgs
from sim.segnet import UNetLite, n_params


@dataclass
class SegSet:
    """Training or validation samples of one source, at the working size (controller.segmentation).

    `classes` 0/1/2 (255 = not labelled); `ripeness` the RIPENESS id per fruit pixel (−1 unknown);
    `core` 1 in a fruit's inner part, 0 elsewhere; `depth` uint16 mm or None (a photo). A `real`
    set labels fruits only: its non-fruit pixels may be peduncle, so it teaches tomato / not tomato."""

    name: str
    real: bool
    images: list[np.ndarray]
    depths: list[np.ndarray | None]
    classes: list[np.ndarray]
    ripeness: list[np.ndarray]
    core: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.images)


def core_target(instances: np.ndarray) -> np.ndarray:
    """1 where a pixel lies deeper inside its fruit than 40 % of the fruit's deepest pixel (≥ 1.5 px)."""
    core = np.zeros(instances.shape, np.uint8)
    for k in np.unique(instances):
        if k == 0:
            continue
        m = (instances == k).astype(np.uint8)
        d = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        core[d >= max(1.5, 0.4 * float(d.max()))] = 1
    return core


def load_synthetic(root: Path, progress: bool = True) -> SegSet:
    """A rendered split (harvest dataset) at the working size, cached beside it."""
    frames = read_index(root)
    size = working_size(INPUT_WIDTH * 2, INPUT_HEIGHT * 2)
    cache = root / f"cache-v2-{size[0]}x{size[1]}.npz"
    seeds = [int(f["seed"]) for f in frames]
    if not seeds:
        raise ValueError(f"{root} holds no frames")
    if cache.exists():
        d = np.load(cache, allow_pickle=False)
        if list(d["seeds"]) == seeds:
            return SegSet(f"synthetic:{root}", False, list(d["images"]), list(d["depths"]), list(d["classes"]),
                          list(d["ripeness"]), list(d["core"]))
    from tqdm import tqdm

    n = len(frames)
    imgs = np.empty((n, size[1], size[0], 3), np.uint8)
    depths = np.empty((n, size[1], size[0]), np.uint16)
    classes = np.empty((n, size[1], size[0]), np.uint8)
    ripe = np.empty((n, size[1], size[0]), np.int8)
    core = np.empty((n, size[1], size[0]), np.uint8)
    for i, f in enumerate(tqdm(frames, desc=f"load {root}", disable=not progress, mininterval=5)):
        bgr = cv2.imread(str(root / f["files"]["color"]), cv2.IMREAD_COLOR)
        dep = cv2.imread(str(root / f["files"]["depth"]), cv2.IMREAD_UNCHANGED)
        m = cv2.imread(str(root / f["files"]["mask"]), cv2.IMREAD_UNCHANGED)
        ins_file = f["files"].get("instances")
        ins = cv2.imread(str(root / ins_file), cv2.IMREAD_UNCHANGED) if ins_file else None
        if bgr is None or m is None or dep is None or dep.dtype != np.uint16 or (ins_file and ins is None):
            raise ValueError(f"{root}: frame {f['seed']} has a missing or unreadable image")
        imgs[i] = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size, interpolation=cv2.INTER_AREA)
        depths[i] = cv2.resize(dep, size, interpolation=cv2.INTER_NEAREST)
        classes[i] = cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
        if ins is None:  # a frame of an older dataset: one fruit, its ripeness from the appearance
            inst = (classes[i] == CLASS_TOMATO).astype(np.int32)
            table = {"1": {"class": "tomato", "ripeness": f.get("appearance", {}).get("tomato", "ripe")}}
        else:
            inst = cv2.resize(ins, size, interpolation=cv2.INTER_NEAREST).astype(np.int32)
            table = f["truth"].get("instances", {})
        inst[classes[i] != CLASS_TOMATO] = 0
        lut = np.full(int(inst.max()) + 1, -1, np.int8)
        for k, v in table.items():
            r = RIPENESS_OF.get(str(v.get("ripeness")))
            if v.get("class") == "tomato" and r is not None and int(k) < len(lut):
                lut[int(k)] = RIPENESS.index(r)
        ripe[i] = lut[inst]
        core[i] = core_target(inst)
    np.savez(cache, images=imgs, depths=depths, classes=classes, ripeness=ripe, core=core, seeds=np.array(seeds))
    return SegSet(f"synthetic:{root}", False, list(imgs), list(depths), list(classes), list(ripe), list(core))


def load_real(root: Path, fmt: str | None, split: str, val_share: float) -> SegSet:
    """The photos of a labelled folder on one side of the held-out split (controller.photos.split_of),
    at the working size. Broken files are reported and left out."""
    from controller.photos import read_photos, split_of

    ps = read_photos(root, fmt)
    for p in ps.problems:
        print(f"[data] left out: {p}", flush=True)
    out = SegSet(f"real:{root}", True, [], [], [], [], [])
    for photo in ps.photos:
        if split_of(photo, val_share) != split:
            continue
        rgb = photo.read_rgb()
        size = working_size(rgb.shape[1], rgb.shape[0])
        cls, inst, ripe = photo.labels(*size)
        out.images.append(cv2.resize(rgb, size, interpolation=cv2.INTER_AREA))
        out.depths.append(None)
        out.classes.append(cls)
        out.ripeness.append(ripe)
        out.core.append(core_target(inst))
    if not out.images:
        raise ValueError(f"{root}: no photo falls in the {split} split")
    return out


def parse_sources(specs: tuple[str, ...]) -> list[tuple[str, Path, str | None]]:
    """`synthetic:DIR` / `real:DIR[:FORMAT]` → (kind, folder, format)."""
    out = []
    for spec in specs:
        kind, _, rest = spec.partition(":")
        if kind not in ("synthetic", "real") or not rest:
            raise ValueError(f"--data {spec!r}: expected synthetic:DIR or real:DIR[:FORMAT]")
        fmt = None
        if kind == "real" and ":" in rest:
            rest, fmt = rest.rsplit(":", 1)
        folder = Path(rest)
        if not folder.exists():
            raise ValueError(f"--data {spec!r}: {folder} does not exist")
        out.append((kind, folder, fmt))
    return out


def load_sources(specs: tuple[str, ...], val_share: float) -> tuple[list[SegSet], list[SegSet]]:
    """(training sets, validation sets) of every --data source."""
    train, val = [], []
    for kind, folder, fmt in parse_sources(specs):
        if kind == "synthetic":
            train.append(load_synthetic(folder / "train"))
            if (folder / "val").exists():
                val.append(load_synthetic(folder / "val"))
        else:
            train.append(load_real(folder, fmt, "train", val_share))
            try:
                val.append(load_real(folder, fmt, "val", val_share))
            except ValueError:
                print(f"[data] {folder}: no photo on the held-out side; it is not validated", flush=True)
    return train, val


def normalise(imgs: np.ndarray, depths: np.ndarray) -> th.Tensor:
    """(n, H, W, 3) uint8 + (n, H, W) uint16 mm (0 = none) → (n, 4, H, W) float32, as
    controller.segmentation.preprocess."""
    x = th.as_tensor(imgs).float().div_(255.0).permute(0, 3, 1, 2)
    x = (x - th.tensor(MEAN).view(1, 3, 1, 1)) / th.tensor(STD).view(1, 3, 1, 1)
    d = th.as_tensor(depths.astype(np.float32) * 1e-3).clamp_(max=DEPTH_CLIP).sub_(DEPTH_MEAN).div_(DEPTH_STD)
    return th.cat([x, d.unsqueeze(1)], dim=1)


def augment(img: np.ndarray, depth: np.ndarray | None, labels: list[np.ndarray], crop: tuple[int, int],
            rng: np.random.Generator, real: bool, depth_drop: float) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Random scale and crop, flip, colour jitter, noise, blur and JPEG loss of one sample; its label
    maps follow with nearest-neighbour. Depth (zeros when the sample has none, or dropped with
    probability `depth_drop`, so the network works from colour alone) gets extra holes; its values
    are not scaled (a zoomed crop is a narrower view from the same place, not a closer camera)."""
    ch, cw = crop
    s = rng.uniform(0.7, 1.4)
    h, w = img.shape[:2]
    rh, rw = min(h, int(ch / s)), min(w, int(cw / s))
    y0, x0 = int(rng.integers(0, h - rh + 1)), int(rng.integers(0, w - rw + 1))
    im = cv2.resize(img[y0:y0 + rh, x0:x0 + rw], (cw, ch), interpolation=cv2.INTER_LINEAR)
    labs = [cv2.resize(np.ascontiguousarray(lb[y0:y0 + rh, x0:x0 + rw]), (cw, ch), interpolation=cv2.INTER_NEAREST)
            for lb in labels]
    if depth is None or rng.uniform() < depth_drop:
        dp = np.zeros((ch, cw), np.uint16)
    else:
        dp = cv2.resize(depth[y0:y0 + rh, x0:x0 + rw], (cw, ch), interpolation=cv2.INTER_NEAREST)
        if rng.uniform() < 0.3:
            dp = np.where(rng.uniform(size=dp.shape) < rng.uniform(0.0, 0.1), 0, dp).astype(np.uint16)
    if rng.uniform() < 0.5:
        im, dp, labs = im[:, ::-1], dp[:, ::-1], [lb[:, ::-1] for lb in labs]
    hsv = cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-3, 3)) % 180
    hsv[..., 1] *= rng.uniform(0.7, 1.3)
    hsv[..., 2] *= rng.uniform(0.6, 1.4)
    im = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    im = (im - im.mean()) * rng.uniform(0.75, 1.25) + im.mean() + rng.normal(0, rng.uniform(0, 8), im.shape)
    im = np.clip(im, 0, 255).astype(np.uint8)
    if rng.uniform() < (0.2 if real else 0.4):
        im = cv2.GaussianBlur(im, (3, 3) if rng.uniform() < 0.7 else (5, 5), 0)
    if not real and rng.uniform() < 0.5:  # the photos are JPEGs
        ok, buf = cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 95))])
        im = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else im
    return np.ascontiguousarray(im), np.ascontiguousarray(dp), [np.ascontiguousarray(lb) for lb in labs]


def seg_loss(out: tuple[th.Tensor, th.Tensor, th.Tensor], cls: th.Tensor, ripe: th.Tensor, core: th.Tensor,
             real: th.Tensor, weights: th.Tensor) -> tuple[th.Tensor, dict]:
    """Class loss (weighted cross-entropy plus soft Dice of tomato and branch on rendered samples;
    tomato against the rest on photos, whose peduncles are not labelled), ripeness cross-entropy on
    labelled fruit pixels, core binary cross-entropy on fruit pixels."""
    logits, r_logits, c_logits = out
    parts = {}
    syn = ~real
    loss = logits.new_zeros(())
    if syn.any():
        lg, tg = logits[syn], cls[syn]
        ce = F.cross_entropy(lg, tg, weight=weights)
        prob = lg.softmax(1)
        onehot = F.one_hot(tg, lg.shape[1]).permute(0, 3, 1, 2).float()
        inter = (prob * onehot).sum((0, 2, 3))
        dice = 1 - (2 * inter + 1) / (prob.sum((0, 2, 3)) + onehot.sum((0, 2, 3)) + 1)
        parts["synthetic"] = ce + dice[1:].mean()
        loss = loss + parts["synthetic"]
    if real.any():
        lg, tg = logits[real], cls[real]
        z = lg[:, CLASS_TOMATO] - th.logsumexp(lg[:, [0, 2]], dim=1)
        t = (tg == CLASS_TOMATO).float()
        bce = F.binary_cross_entropy_with_logits(z, t, pos_weight=th.tensor(2.0))
        p = th.sigmoid(z)
        dice = 1 - (2 * (p * t).sum() + 1) / (p.sum() + t.sum() + 1)
        parts["real"] = bce + dice
        loss = loss + parts["real"]
    lab = ripe >= 0
    if lab.any():
        parts["ripeness"] = F.cross_entropy(r_logits.permute(0, 2, 3, 1)[lab], ripe[lab].long())
        loss = loss + 0.5 * parts["ripeness"]
    fruit = cls == CLASS_TOMATO
    if fruit.any():
        parts["core"] = F.binary_cross_entropy_with_logits(c_logits[:, 0][fruit], core[fruit].float())
        loss = loss + 0.5 * parts["core"]
    return loss, {k: float(v.detach()) for k, v in parts.items()}


def evaluate_set(model: th.nn.Module, data: SegSet, depth: bool = True) -> dict:
    """Metrics of `model` on one set at the working size: the class confusion (tomato / rest on
    photos), ripeness accuracy on labelled fruit pixels."""
    model.eval()
    n = len(CLASSES)
    conf = np.zeros((n, n), np.int64)
    r_ok = r_n = 0
    with th.inference_mode():
        for i in range(len(data)):
            d = data.depths[i] if (depth and data.depths[i] is not None) else np.zeros(data.classes[i].shape, np.uint16)
            lg, rl, _ = model(normalise(data.images[i][None], d[None]))
            pred = lg.argmax(1)[0].numpy()
            truth = data.classes[i]
            if data.real:
                pred = np.where(pred == CLASS_TOMATO, CLASS_TOMATO, 0)
            conf += confusion(pred, truth)
            lab = (data.ripeness[i] >= 0) & (pred == CLASS_TOMATO)
            r_ok += int((rl.argmax(1)[0].numpy()[lab] == data.ripeness[i][lab]).sum())
            r_n += int(lab.sum())
    m = seg_metrics(conf)
    if data.real:
        m = {"tomato_iou": m["iou"]["tomato"], "pixel_accuracy": m["pixel_accuracy"]}
    m["ripeness_pixel_accuracy"] = r_ok / r_n if r_n else float("nan")
    return m


def _short(name: str) -> str:
    """"synthetic:data/gh/val" → "synthetic_gh", "real:../photos/yolo-seg" → "real_yolo_seg"."""
    kind, _, path = name.partition(":")
    parts = Path(path).parts
    tail = parts[-2] if kind == "synthetic" and len(parts) > 1 else parts[-1]
    return f"{kind}_{tail}".replace("-", "_")


def _sample_batch(sets: list[SegSet], shares: list[float], batch: int, rng: np.random.Generator):
    counts = rng.multinomial(batch, shares)
    return [(s, int(rng.integers(len(s)))) for s, c in zip(sets, counts) for _ in range(c)]


def train_segmenter(args: SegArgs) -> Path:
    th.set_num_threads(args.threads)
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    last = run / "last.pt"
    if last.exists() and not args.resume:
        raise ValueError(f"{run} already holds a run; pass --resume to continue it or remove it")
    train, val = load_sources(tuple(args.data), args.val_share)
    for s in train + val:
        print(f"[data] {s.name}: {len(s)} {'photos' if s.real else 'frames'}", flush=True)
    real_sets = [s for s in train if s.real]
    syn_sets = [s for s in train if not s.real]
    shares = ([args.real_share / len(real_sets)] * len(real_sets) if real_sets else []) + \
             ([(1 - (args.real_share if real_sets else 0)) / len(syn_sets)] * len(syn_sets) if syn_sets else [])
    ordered = real_sets + syn_sets
    shares = list(np.array(shares) / np.sum(shares))
    model = UNetLite(args.width, arch=args.arch)
    if args.init and not (args.resume and last.exists()):
        ck = th.load(args.init, weights_only=True, map_location="cpu")
        own = model.state_dict()
        given = {k: v for k, v in (ck["model"] if "model" in ck else ck).items()
                 if k in own and own[k].shape == v.shape}  # a head of another shape starts afresh
        missing, _ = model.load_state_dict(given, strict=False)
        print(f"[init] {args.init}: {len(given)} tensors taken, {len(missing)} new", flush=True)
    if args.heads_only:  # the trunk and the class head keep --init's weights and statistics
        for name, p in model.named_parameters():
            p.requires_grad = name.startswith(("ripeness_head.", "core_head."))
    opt = th.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=args.lr, weight_decay=1e-4)
    per_epoch = args.steps_per_epoch
    total = max(1, args.epochs * per_epoch)
    warm = max(1, total // 20)

    def lr_factor(step: int) -> float:  # linear warm-up, cosine decay to 2 %; a pure function of the step,
        if step < warm:                 # so a resumed run with more epochs stretches its schedule
            return (step + 1) / warm
        t = min(1.0, (step - warm) / max(1, total - warm))
        return float(0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * t)))

    sched = th.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    rng = np.random.default_rng(args.seed)
    th.manual_seed(args.seed)
    start, best, wall0 = 0, -1.0, 0.0
    if args.resume and last.exists():
        ck = th.load(last, weights_only=False)
        if ck["args"]["width"] != args.width or ck["args"].get("arch", "v1") != args.arch:
            raise ValueError(f"{last} is a width-{ck['args']['width']} {ck['args'].get('arch', 'v1')} segmenter, "
                             f"not width {args.width} {args.arch}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        rng.bit_generator.state = ck["rng"]
        start, best, wall0 = ck["epoch"], ck["best"], ck["wall_s"]
    (run / "args.json").write_text(json.dumps({**asdict(args), "params": n_params(model),
                                               "sets": {s.name: len(s) for s in train + val}}, indent=2))
    weights = th.tensor(args.class_weights)
    from tqdm import tqdm

    t0 = time.time()
    for epoch in range(start, args.epochs):
        model.train()
        if args.heads_only:  # the trunk's batch-norm statistics stay --init's
            model.eval()
            model.ripeness_head.train()
            model.core_head.train()
        losses = []
        bar = tqdm(range(per_epoch), desc=f"segmenter epoch {epoch + 1}/{args.epochs}", mininterval=10)
        for b in bar:
            picks = _sample_batch(ordered, shares, args.batch, rng)
            trip = [augment(s.images[i], s.depths[i], [s.classes[i], s.ripeness[i], s.core[i]], args.crop, rng,
                            s.real, args.depth_drop) for s, i in picks]
            x = normalise(np.stack([t[0] for t in trip]), np.stack([t[1] for t in trip]))
            cls = th.as_tensor(np.stack([t[2][0] for t in trip])).long()
            ripe = th.as_tensor(np.stack([t[2][1] for t in trip])).long()
            core = th.as_tensor(np.stack([t[2][2] for t in trip]))
            real = th.as_tensor([s.real for s, _ in picks])
            loss, parts = seg_loss(model(x), cls, ripe, core, real, weights)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            if b % 20 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
        row = {"epoch": epoch + 1, "step": (epoch + 1) * per_epoch, "wall_s": 0.0,
               "loss": round(float(np.mean(losses)), 4)}
        score = []
        for vs in val:
            m = evaluate_set(model, vs)
            key = _short(vs.name)
            if vs.real:
                row[f"{key}_tomato_iou"] = round(m["tomato_iou"], 4)
            else:
                row[f"{key}_miou"] = round(m["miou"], 4)
                row[f"{key}_iou_branch"] = round(m["iou"]["branch"], 4)
                score.append(m["miou"])
            row[f"{key}_ripeness_px"] = round(m["ripeness_pixel_accuracy"], 4)
        wall = wall0 + time.time() - t0
        row["wall_s"] = round(wall, 1)
        append_row(run / "metrics.csv", row)
        print(f"[val] epoch {epoch + 1}: " + " ".join(f"{k} {v}" for k, v in row.items()), flush=True)
        syn_score = float(np.mean(score)) if score else -float(row["loss"])
        if syn_score > best:  # chosen on rendered validation frames only: the held-out photos stay unseen
            best = syn_score
            th.save({"model": model.state_dict(), "width": args.width, "arch": args.arch, "epoch": epoch + 1,
                     "val": row}, run / "best.pt")
        tmp = run / "last.pt.tmp"
        th.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                 "epoch": epoch + 1, "best": best, "wall_s": wall, "rng": rng.bit_generator.state,
                 "args": asdict(args), "val": row}, tmp)
        os.replace(tmp, last)
        plot_seg_curves(run)
    return run


def plot_seg_curves(run: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader((run / "metrics.csv").open()))
    x = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    ax[0].plot(x, [float(r["loss"]) for r in rows])
    ax[0].set_xlabel("training step")
    ax[0].set_ylabel("training loss")
    for k in rows[0]:
        if k.endswith(("_miou", "_iou_branch", "_tomato_iou", "_ripeness_px")):
            ax[1].plot(x, [float(r[k]) for r in rows], label=k)
    ax[1].set_xlabel("training step")
    ax[1].set_ylim(0, 1)
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(run / "curves.png", dpi=90)
    plt.close(fig)


def load_segmenter(path: str | Path) -> th.nn.Module:
    """A trained UNetLite from a best.pt / last.pt checkpoint (eval mode)."""
    ck = th.load(path, weights_only=True, map_location="cpu")  # tensors and plain data only
    if not isinstance(ck, dict) or "model" not in ck:
        raise ValueError(f"{path} is not a segmenter checkpoint")
    width = ck.get("width") or ck.get("args", {}).get("width", 16)
    arch = ck.get("arch") or ck.get("args", {}).get("arch", "v1")  # checkpoints that name no architecture are v1
    model = UNetLite(width, arch=arch)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: not a UNetLite segmenter ({str(exc).splitlines()[0]})") from None
    return model.eval()
