"""`harvest train | sweep | eval | compare | export | train-seg | eval-seg | eval-photos`: learning and scoring
the models."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from controller.options import option
from harvest.common import (
    TIER_HELP,
    TIERS,
    CliError,
    command,
    fresh_output,
    need_sim,
    output_dir,
    output_file,
    seeds,
    write_json,
)

HELD_OUT = "1000000:500"
SEEDS_HELP = "START:COUNT scene seeds (START >= 1,000,000)"


@dataclass
class EvalOptions:
    policy: str = option("decoupled", "decoupled | mlp | hint | goal-hint | rrt | rrt-constrained | PATH (.pt, .zip or .onnx)")
    seeds: str = option(HELD_OUT, SEEDS_HELP)
    tier: str = option("simple", TIER_HELP, choices=TIERS)
    json: str | None = option(None, "write the metrics here too")
    target_noise_mm: float = option(0.0, "std of a per-episode offset of the observed targets (mm)", min=0.0)
    close_in_mm: float | None = option(None, "after each success, run the controller's close-in to this radius "
                                       "and report contacts (mm)", above=0.0)
    route: bool = option(False, "the goal hint goes around the plant that the look's depth cloud shows, as on the "
                                "robot with policy.route (controller.route); policies that read the goal hint only")


@dataclass
class CompareOptions:
    seeds: str = option(HELD_OUT, SEEDS_HELP)
    tier: str = option("simple", TIER_HELP, choices=TIERS)
    json: str = option("out/compare/compare.json", "also writes .md and .png beside it")
    rrt_time_limit: float = option(5.0, "seconds of planning per scene before RRT gives up", above=0.0)


@dataclass
class ExportOptions:
    what: str = option(None, "which network", choices=("policy", "segmenter"), positional=True)
    run: str | None = option(None, "training run folder (runs/<arch>-<preset>-<layout>-s<seed>; segmenter: "
                             "runs/segmenter)")
    checkpoint: str = option("best.zip", "policy: best.zip or snapshots/model-N.zip; segmenter: best.pt")
    out: str = option("models", "where the model files and cards go")
    seeds: str = option(HELD_OUT, "held-out scenes the card's metrics come from")
    tier: str = option("greenhouse", "segmenter: the tier of those scenes; " + TIER_HELP, choices=TIERS)
    photos: str | None = option(None, "segmenter: labelled photo folders (comma-separated) whose held-out side is "
                                "scored into the card")
    int8: bool = option(False, "segmenter: ship the 8-bit network (static quantisation, calibrated on rendered "
                        "training frames and the photos' training side)")


@dataclass
class EvalSegOptions:
    seeds: str = option(HELD_OUT, SEEDS_HELP)
    model: str | None = option(None, "segmenter ONNX (default models/segmenter.onnx)")
    json: str | None = option(None, "write the metrics here too")
    tier: str = option("simple", TIER_HELP, choices=TIERS)
    depth: bool = option(True, "score from colour alone (the depth channel left empty)", flag="--no-depth")


@dataclass
class EvalPhotosOptions:
    data: str = option(None, "folder of labelled photos", required=True)
    format: str | None = option(None, "label format (default: detected from the folder)",
                                choices=["supervisely", "yolo-seg", "coco"])
    json: str | None = option(None, "write the figures here too")
    model: str | None = option(None, "segmenter ONNX (default models/segmenter.onnx)")
    masks_out: str | None = option(None, "write each photo's predicted mask here as <photo file name>.png")
    picture: str | None = option(None, "PNG of a few photos with predicted and labelled outlines "
                                        "(default: beside --json)")
    split: str = option("all", "which photos: all, or the held-out val (or train) side of controller.photos.split_of",
                        choices=["all", "val", "train"])
    min_fruit_px: int = option(32, "fruits count when they show more than this squared (px)", min=1)


@dataclass
class SweepOptions:
    config: str = option(None, "the sweep file (TOML: [sweep], [base], [grid], [recipes.NAME])", positional=True)
    workers: int = option(2, "CPUs of the Ray instance started here (a cluster named by RAY_ADDRESS has its own)",
                          min=1)
    runs: str = option("runs", "the folder whose sweeps/<name>/ holds the trials")
    dry_run: bool = option(False, "list the trials and what is already done, run nothing")


def cmd_sweep(o: SweepOptions) -> int:
    from sim.sweep import load_sweep

    try:
        sweep = load_sweep(o.config)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if o.dry_run:
        from sim.sweep import trial_status

        write_json({"sweep": sweep.name, "trials": trial_status(sweep, o.runs)}, None)
        return 0
    output_dir(str(Path(o.runs) / "sweeps" / sweep.name), "the sweep folder")
    need_sim()
    from sim.sweep import run_sweep

    results = run_sweep(sweep, o.runs, o.workers, log=lambda m: print(m, file=sys.stderr, flush=True))
    write_json({"sweep": sweep.name, "folder": str(Path(o.runs) / "sweeps" / sweep.name),
                "trials": [{k: r.get(k) for k in ("trial", "status", "metrics", "error", "wall_s")} for r in results]},
               None)
    return 0 if all(r["status"] == "done" for r in results) else 1


def run_training(module: str, function: str, args, folder: Path) -> int:
    """Run a training job (`<module>.<function>(args)`) writing into `folder`; print its run folder.
    A run refused at its start leaves no folder behind."""
    output_dir(str(folder), "the run folder")
    need_sim()
    import importlib

    try:
        with fresh_output(folder):
            run = getattr(importlib.import_module(module), function)(args)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps({"run": str(run)}))
    return 0


def cmd_eval(o: EvalOptions) -> int:
    from controller.observation import get_layout
    from controller.runtime import ModelError

    seed_list = seeds(o.seeds)
    output_file(o.json, "--json")
    need_sim()
    from sim.evaluate import evaluate
    from sim.policies import load_policy

    env = planner = None
    if o.policy in ("rrt", "rrt-constrained"):
        from sim.compare import PlannedReplay
        from sim.env import DualArmHarvestEnv, EnvConfig
        from sim.scenebank import load_or_sample

        env = DualArmHarvestEnv(EnvConfig(tier=o.tier), scenes=load_or_sample(seed_list, progress=True, tier=o.tier))
        policy = planner = PlannedReplay(env, constrained=o.policy == "rrt-constrained")
        layout, label = "relative", f"{o.policy} (RRT-Connect, 5 s per scene, path replayed)"
    else:
        try:
            policy, layout, label = load_policy(o.policy)
        except (ValueError, FileNotFoundError, ModelError) as exc:
            raise CliError(str(exc)) from None
    if o.route and (env is not None or not get_layout(layout).goal_hint_indices):
        raise CliError(f"--route steers the goal hint; the {o.policy} policy does not read one")
    res = evaluate(policy, seed_list, layout=layout, target_noise=o.target_noise_mm / 1000.0, progress=True,
                   close_in_radius=None if o.close_in_mm is None else o.close_in_mm / 1000.0, tier=o.tier, env=env,
                   route=o.route)
    res["policy"] = label
    res["route"] = o.route
    if planner is not None:
        res["plan_status"] = planner.statuses
        env.close()
    write_json(res, o.json)
    return 0


def cmd_compare(o: CompareOptions) -> int:
    need_sim()
    from controller.runtime import ModelError
    from sim.compare import run_compare

    seed_list = seeds(o.seeds)
    output_file(o.json, "--json")
    try:
        report = run_compare(seed_list, Path(o.json), o.rrt_time_limit, tier=o.tier)
    except (ValueError, ModelError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(report.get("files", {}), indent=2))
    return 0


def cmd_export(o: ExportOptions) -> int:
    need_sim()
    seed_list = seeds(o.seeds)
    output_dir(o.out, "--out")
    if o.what == "segmenter":
        run = Path(o.run or "runs/segmenter")
        ckpt = "best.pt" if o.checkpoint == "best.zip" else o.checkpoint
        if not (run / ckpt).exists() or not (run / "args.json").exists():
            raise CliError(f"{run} holds no {ckpt} of a segmenter run (harvest train-seg)")
        from export.segmenter import ship_segmenter

        photos = [Path(p) for p in o.photos.split(",") if p] if o.photos else []
        try:
            out = ship_segmenter(run, ckpt, Path(o.out), seed_list, tier=o.tier, photos=photos, int8=o.int8)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        write_json(out, None)
        return 0
    if not o.run:
        raise CliError("export policy needs --run DIR (a training run directory)")
    run = Path(o.run)
    if not (run / o.checkpoint).exists() or not (run / "arch.json").exists():
        raise CliError(f"{run} holds no {o.checkpoint} of a training run")
    from export.ship import ship_policy

    write_json(ship_policy(run, o.checkpoint, Path(o.out), evaluate_seeds=seed_list), None)
    return 0


def segmenter_model(path: str | None) -> Path:
    """The segmenter file to use: `path`, or the shipped one (CliError when missing)."""
    from sim import MODELS

    model = Path(path) if path else MODELS / "segmenter.onnx"
    if not model.exists():
        raise CliError(f"segmenter {model} is missing (train one: harvest train-seg, then harvest export segmenter)")
    return model


def cmd_eval_seg(o: EvalSegOptions) -> int:
    need_sim()
    from controller.runtime import ModelError
    from sim.perception_eval import eval_segmenter

    seed_list = seeds(o.seeds)
    output_file(o.json, "--json")
    try:
        res = eval_segmenter(seed_list, segmenter_model(o.model), tier=o.tier, depth=o.depth)
    except (ValueError, ModelError) as exc:
        raise CliError(str(exc)) from None
    write_json(res, o.json)
    return 0


def cmd_eval_photos(o: EvalPhotosOptions) -> int:
    """Score the segmenter on labelled photos (no simulator needed: this runs on the robot PC too)."""
    from controller.photo_eval import outline_picture, score_photos
    from controller.photos import PhotoSetError, read_photos, split_of
    from controller.runtime import ModelError
    from controller.segmentation import OnnxSegmenter

    out = output_file(o.json, "--json")
    pic = output_file(o.picture, "--picture") or (out.with_suffix(".png") if out else None)
    masks = output_dir(o.masks_out, "--masks-out") if o.masks_out else None
    try:
        ps = read_photos(o.data, o.format)
    except PhotoSetError as exc:
        raise CliError(str(exc)) from None
    for p in ps.problems:
        print(f"warning: left out {p}", file=sys.stderr)
    photos = [p for p in ps.photos if o.split == "all" or split_of(p) == o.split]
    if not photos:
        raise CliError(f"{o.data}: no photo on the {o.split} side")
    try:
        seg = OnnxSegmenter(segmenter_model(o.model), threads=1)
    except (ValueError, ModelError) as exc:
        raise CliError(str(exc)) from None

    def progress(i: int, n: int) -> None:
        if i % 10 == 0 or i == n:
            print(f"scored {i}/{n} photos", file=sys.stderr, flush=True)

    figures, shown = score_photos(seg, photos, masks, o.min_fruit_px, progress)
    figures["problems"] = ps.problems + figures["problems"]
    figures.update({"data": str(o.data), "format": ps.format, "split": o.split, "model": str(seg.path),
                    "model_sha256": seg.card.get("sha256"), "threads": 1})
    if pic is not None:
        outline_picture(shown, pic)
        figures["picture"] = str(pic)
    write_json(figures, o.json)
    return 0


def run_train(args) -> int:
    from controller.options import given
    from sim.run_args import TrainArgs

    try:
        picked = given(TrainArgs, args)
        a = TrainArgs.from_preset(picked.pop("preset", "cpu"), **picked)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return run_training("sim.train", "train", a, Path(a.runs) / a.run_name)


def register(sub) -> None:
    from controller.options import add_options
    from harvest.common import options
    from sim.run_args import SegArgs, TrainArgs

    p = sub.add_parser("train", help="train the SAC approach policy")
    add_options(p, TrainArgs)
    p.set_defaults(func=run_train)
    command(sub, "sweep", "train and score many runs (seed x architecture x recipe) through Ray", SweepOptions,
            cmd_sweep)
    command(sub, "eval", "evaluate a policy on held-out scenes", EvalOptions, cmd_eval)
    command(sub, "compare", "decoupled vs MLP policy vs RRT-Connect on the same scenes (JSON, Markdown, PNG)",
            CompareOptions, cmd_compare)
    command(sub, "export", "export a trained network to ONNX (with its card) into models/", ExportOptions, cmd_export)
    p = sub.add_parser("train-seg", help="train the U-Net-like segmenter on rendered frames and labelled photos")
    add_options(p, SegArgs)
    p.add_argument("--data", action="append", metavar="KIND:DIR",
                   help="synthetic:DIR (harvest dataset, with train/ and val/) or real:DIR[:FORMAT] (labelled "
                        "photos: supervisely, yolo-seg, coco; a fifth held out); repeat for several "
                        "(default: synthetic:data/frames)")

    def run_seg(args) -> int:
        a = options(SegArgs, args, **({"data": tuple(args.data)} if args.data else {}))
        return run_training("sim.train_seg", "train_segmenter", a, Path(a.run))

    p.set_defaults(func=run_seg)
    command(sub, "eval-seg", "score the segmenter on frames rendered from held-out scene seeds", EvalSegOptions,
            cmd_eval_seg)
    command(sub, "eval-photos", "score the segmenter on labelled photos (Supervisely, YOLO-seg, COCO)",
            EvalPhotosOptions, cmd_eval_photos)
