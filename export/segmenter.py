"""Segmenter export: a trained UNetLite checkpoint → models/segmenter.pt and segmenter.onnx + cards.

ONNX: input `image` (1, 4, H, W) float32 normalised RGB-D (H, W: the working size, any multiple
of 16), outputs `logits` (1, 3, H, W), `ripeness` (1, 3, H, W) and `core` (1, 1, H, W); opset 20,
weights inside the one file, fingerprint (classes, ripeness stages, input rule, normalisation,
outputs) and card in the metadata. Parity: argmax of ONNX Runtime against torch on rendered frames.
"""

from __future__ import annotations

import csv
import json
import platform
import time
from pathlib import Path

import numpy as np
import onnx
import torch as th

from controller.runtime import CARD_KEY, FINGERPRINT_KEY, card_path, sha256_file
from controller.segmentation import (
    IN_CHANNELS,
    INPUT_HEIGHT,
    INPUT_WIDTH,
    OUTPUTS,
    OnnxSegmenter,
    preprocess,
    segmenter_fingerprint,
)
from controller.signing import write_signed_card
from export.policy import OPSET, set_metadata
from sim.train_seg import load_segmenter


def export_segmenter(model: th.nn.Module, dst: Path, card: dict,
                     calibration: list[tuple[np.ndarray, np.ndarray | None]] | None = None) -> dict:
    """Write `dst` (.onnx) and its card `dst.json`; returns the card. With `calibration` frames
    ((rgb, depth) pairs), the file is the 8-bit version of the network (export/quantize.py)."""
    model = model.eval()
    example = th.zeros(1, IN_CHANNELS, INPUT_HEIGHT, INPUT_WIDTH)
    dst.parent.mkdir(parents=True, exist_ok=True)
    h, w = th.export.Dim("h16", min=1, max=64), th.export.Dim("w16", min=1, max=64)
    fp = segmenter_fingerprint()
    if calibration:
        card = {**card, "precision": "int8"}
    float_path = dst.with_suffix(".float.onnx") if calibration else dst
    th.onnx.export(model, (example,), str(float_path), input_names=["image"], output_names=list(OUTPUTS),
                   opset_version=OPSET, dynamo=True, external_data=False,
                   dynamic_shapes=({2: 16 * h, 3: 16 * w},))
    m = onnx.load(str(float_path))
    set_metadata(m, {FINGERPRINT_KEY: json.dumps(fp), CARD_KEY: json.dumps(card)})
    onnx.checker.check_model(m)
    onnx.save(m, str(float_path))
    if calibration:
        from export.quantize import quantize_segmenter

        card = {**card, "quantisation": quantize_segmenter(float_path, dst, calibration)}
        float_path.unlink()
    card = {**card, "fingerprint": fp, "opset": OPSET, "sha256": sha256_file(dst)}
    return write_signed_card(card_path(dst), card)


def argmax_parity(model: th.nn.Module, onnx_path: Path, frames: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Share of pixels whose class is the same through torch and ONNX Runtime, and max |Δlogit|,
    over (rgb, depth) frames."""
    seg = OnnxSegmenter(onnx_path)
    same = total = 0
    worst = 0.0
    with th.inference_mode():
        for rgb, depth in frames:
            x = preprocess(rgb, depth)
            ref = model(th.as_tensor(x))[0].numpy()[0]
            got = seg.logits(rgb, depth)
            worst = max(worst, float(np.abs(ref - got).max()))
            same += int((ref.argmax(0) == got.argmax(0)).sum())
            total += ref.shape[1] * ref.shape[2]
    return {"frames": len(frames), "argmax_agreement": same / max(total, 1), "max_abs_logit_diff": worst}


PHOTO_LICENCE = ("Laboro Tomato (Laboro.AI Inc.), CC BY-NC-SA 4.0 "
                 "(https://creativecommons.org/licenses/by-nc-sa/4.0/): non-commercial use, share alike, "
                 "with attribution; the weights learnt from these photos carry that licence")


def seg_command(args: dict) -> str:
    """The `harvest train-seg` line that reproduces a run from its args.json: every --data, and
    every option that differs from its default."""
    from dataclasses import fields

    from sim.run_args import SegArgs

    parts = ["harvest train-seg"] + [f"--data {d}" for d in args["data"]]
    for f in fields(SegArgs):
        if f.name in ("data", "resume", "crop", "class_weights") or f.name not in args:
            continue
        default = f.default
        if args[f.name] != default and args[f.name] is not None:
            parts.append(f"--{f.name.replace('_', '-')} {args[f.name]}")
    return " ".join(parts)


def _init_run(init: str | None) -> dict | None:
    """The command and wall time of the run whose checkpoint `init` is (and of the run it started
    from, and so on), when its folder says."""
    if not init or not (Path(init).parent / "args.json").exists():
        return None
    run = Path(init).parent
    a = json.loads((run / "args.json").read_text())
    rows = list(csv.DictReader((run / "metrics.csv").open())) if (run / "metrics.csv").exists() else []
    return {"command": seg_command(a), "wall_s": float(rows[-1]["wall_s"]) if rows else None, "init": a.get("init"),
            "init_run": _init_run(a.get("init"))}


def _data_card(args: dict) -> dict:
    """What the run was trained on, per --data source, with the photos' licence when photos were used."""
    sources = []
    for spec in args["data"]:
        kind, _, rest = spec.partition(":")
        entry = {"source": spec, "kind": kind, "samples": {k: v for k, v in args.get("sets", {}).items()
                                                          if k.split(":", 1)[1].startswith(rest.split(":")[0])}}
        if kind == "synthetic":
            entry["what"] = "frames rendered by sim/dataset.py (harvest dataset), not real photos"
        else:
            entry["what"] = (f"labelled photos; the {args['val_share']:.0%} that controller.photos.split_of puts "
                             "on the val side held out, never trained on")
            if "real-photos" in rest or "laboro" in rest.lower():
                entry["licence"] = PHOTO_LICENCE
        sources.append(entry)
    return {"sources": sources, "real_photos": any(s["kind"] == "real" for s in sources)}


def calibration_frames(photos: list[Path], n_rendered: int = 48, n_photos: int = 16):
    """(rgb, depth) inputs for quantisation: rendered training frames of both tiers and photos from
    the training side of each labelled folder (never the held-out side)."""
    from controller.photos import read_photos, split_of
    from sim.dataset import FrameRenderer

    frames = []
    for tier, n in (("greenhouse", n_rendered * 3 // 4), ("simple", n_rendered // 4)):
        with FrameRenderer(tier) as r:
            frames += [(f.rgb, f.depth) for f in (r.render(s).frame for s in range(1000, 1000 + n))]
    for folder in photos:
        train = [p for p in read_photos(folder).photos if split_of(p) == "train"]
        frames += [(p.read_rgb(), None) for p in train[:n_photos]]
    return frames


def ship_segmenter(run: Path, checkpoint: str, out_dir: Path, eval_seeds: list[int], parity_frames: int = 60,
                   tier: str = "greenhouse", photos: list[Path] | None = None, int8: bool = False) -> dict:
    """Export the run's checkpoint (8-bit with `int8`), check parity, score it on `eval_seeds` of
    `tier` and on the held-out side of each labelled photo folder in `photos`, and write the cards."""
    from sim.dataset import FrameRenderer
    from sim.perception_eval import eval_segmenter

    run = Path(run)
    model = load_segmenter(run / checkpoint)
    args = json.loads((run / "args.json").read_text())
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    wall = float(rows[-1]["wall_s"]) if rows else None
    ck = th.load(run / checkpoint, weights_only=False)
    trained = {
        "command": seg_command(args),
        "seed": args["seed"], "epochs": args["epochs"], "steps": args["epochs"] * args["steps_per_epoch"],
        "checkpoint": checkpoint, "checkpoint_epoch": ck.get("epoch"), "wall_s": wall, "params": args.get("params"),
        "validation_at_checkpoint": ck.get("val"), "init": args.get("init"),
        "init_run": _init_run(args.get("init")),
        "machine": f"{platform.machine()}, 2 CPU cores shared by two runs, no GPU",
    }
    data = _data_card(args)
    out_dir.mkdir(parents=True, exist_ok=True)
    pt = out_dir / "segmenter.pt"
    arch = getattr(model, "arch", "v1")
    th.save({"model": model.state_dict(), "width": args["width"], "arch": arch}, pt)
    card = {"name": "segmenter", "arch": f"UNetLite {arch} width {args['width']}, class, ripeness and fruit-core heads",
            "trained": trained, "data": data, "written": time.strftime("%Y-%m-%d %H:%M:%S")}
    if data["real_photos"]:
        card["licence"] = PHOTO_LICENCE
    write_signed_card(card_path(pt), {**card, "sha256": sha256_file(pt)})
    onnx_path = out_dir / "segmenter.onnx"
    export_segmenter(model, onnx_path, card, calibration_frames(photos or []) if int8 else None)
    frames = []
    for t in ("simple", "greenhouse"):
        with FrameRenderer(t) as r:
            frames += [(f.rgb, f.depth) for f in (r.render(s).frame for s in range(900_500, 900_500 + parity_frames // 2))]
    par = argmax_parity(model, onnx_path, frames)
    metrics = eval_segmenter(eval_seeds, onnx_path, tier=tier)
    metrics.pop("confusion", None)
    full = json.loads(onnx_path.with_suffix(".json").read_text())
    full["parity"] = par
    full["metrics"] = {tier: metrics}
    real = {}
    for folder in photos or []:
        from controller.photo_eval import score_photos
        from controller.photos import read_photos, split_of

        ps = read_photos(folder)
        figures, _ = score_photos(OnnxSegmenter(onnx_path, threads=1), [p for p in ps.photos if split_of(p) == "val"])
        real[str(folder)] = {**figures, "split": "val (controller.photos.split_of)", "format": ps.format}
    if real:
        full["metrics"]["real_photos"] = real
    write_signed_card(card_path(onnx_path), full)
    return {"onnx": str(onnx_path), "pt": str(pt), "parity": par, "metrics": full["metrics"]}
