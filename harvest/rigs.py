"""`harvest demo` and `harvest bench`: the controller against the simulated robot, and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from controller.options import option
from harvest.common import (
    TIER_HELP,
    TIERS,
    CliError,
    command,
    floats,
    fresh_output,
    need_sim,
    output_dir,
    output_file,
    seeds,
    write_json,
)
from harvest.learning import segmenter_model


@dataclass
class DemoOptions:
    episodes: int = option(3, "scenes to harvest", min=1, max=100_000)
    start_seed: int = option(1_000_000, "first scene seed", min=0)
    out: str = option("out/demo", "report, records and picture go here")
    json: str | None = option(None, "write the report here (default OUT/report.json)")
    policy: str = option("shipped", "shipped (models/policy-decoupled.onnx) | hint | goal-hint | PATH.onnx")
    segmenter: str = option("shipped", "shipped (models/segmenter.onnx) | truth (the simulator's mask) | PATH.onnx")
    mode: str = option("truss", "truss: every ripe fruit of a greenhouse truss a scene | fruit: one fruit a "
                       "simple scene", choices=("truss", "fruit"))


@dataclass
class BenchOptions:
    what: str = option(None, "which benchmark", choices=("inference", "perception", "hil", "soak", "calibration",
                                                          "env", "truss", "dashboard"), positional=True)
    tier: str | None = option(None, "env: the tiers to measure, comma-separated (default all); hil, perception: "
                              "the one tier (default simple); truss: the one tier (default greenhouse); " + TIER_HELP)
    steps: int = option(600, "env: steps per tier", min=1, max=10**7)
    json: str | None = option(None, "write the results here")
    n: int = option(5000, "calls per measurement (inference)", min=1)
    seeds: str | None = option(None, "START:COUNT scene seeds (perception: default 1000000:200)")
    model: str | None = option(None, "segmenter ONNX (perception; default models/segmenter.onnx)")
    mask_source: str = option("segmenter", "perception/hil/soak: masks from the segmenter, or the simulator's "
                              "(isolates the geometry)", choices=("segmenter", "truth"))
    policy: str | None = option(None, "hil/soak: ONNX policy (default models/policy-decoupled.onnx)")
    episodes: int | None = option(None, "hil: scenes 1000000 onwards (default 20; dashboard: 8); or give --seeds",
                                  min=1, max=100_000)
    flood_rate: float = option(200.0, "dashboard: requests per second the flooding loopback clients send in all",
                               min=1.0, max=5000.0)
    minutes: float = option(30.0, "soak: duration", above=0.0)
    out: str = option("out/bench", "hil/soak: working folder (records, logs, plots)")
    arm: str = option("both", "calibration: which gripper(s) hold a board", choices=("both", "left", "right"))
    perturb_camera_mm: float = option(0.0, "hil: mount the rig's camera this far (and 0.1 deg per mm) from what "
                                      "the config says; the service then uses the config's extrinsic", min=0.0,
                                      max=200.0)
    perception_noise_mm: str | None = option(None, "hil: localisation noise (mm, std per axis) on each perceived "
                                             "target; a comma-separated list gives a curve")
    calibrate: bool = option(True, "hil with --perturb-camera-mm: skip harvest calibrate (the service keeps "
                             "the drawing's extrinsic)", flag="--no-calibrate")
    stabilize: bool = option(True, "hil: the branch arm does not hold the peduncle (measures what holding it "
                             "gives)", flag="--no-stabilize")
    poses: int | None = option(None, "calibration: views per arm (default: the config schema's)", min=4, max=200)
    loads: str = option("0,1", "hil: the CPU-load conditions: busy processes beside the stack, comma-separated")
    order: str = option("top-down", "truss: the order of the picks (config harvest.truss_order)",
                        choices=("top-down", "nearest"))
    track: bool = option(False, "hil: the service re-perceives the targets during the approach (config "
                         "tracking.enabled)")
    return_speed_deg_s: float | None = option(None, "truss: joint speed of the ways back to the bin "
                                              "(config harvest.return_speed_deg_s; default the config's)",
                                              min=10.0, max=180.0)
    home_speed_deg_s: float | None = option(None, "truss: joint speed of the branch arm's way home at the end "
                                            "(config harvest.home_speed_deg_s; default the config's)",
                                            min=10.0, max=180.0)
    policy_steps_per_cycle: int | None = option(None, "truss: the most policy steps a control cycle of the approach "
                                                "(config harvest.policy_steps_per_cycle; default the config's)",
                                                min=1, max=6)
    look_ahead: bool = option(True, "truss: take each look afresh at PERCEIVE, not on the way to the bin (config "
                              "harvest.look_ahead)", flag="--no-look-ahead")
    route: bool = option(True, "hil, truss: the goal hint keeps its direct line, blind to the plant (config "
                         "harvest.route)", flag="--no-route")
    preshape: bool = option(True, "truss: the approaches leave the jaws wide open, not pre-shaped round what "
                            "they close on (config harvest.preshape_jaws)", flag="--no-preshape")
    hold_first: bool = option(False, "truss: the tomato arm waits short of the first fruit until the branch is "
                              "held, then takes it from a fresh look (config harvest.hold_first)")


def cmd_demo(o: DemoOptions) -> int:
    out = output_dir(o.out, "--out")
    output_file(o.json, "--json")
    need_sim()
    from controller.runtime import ModelError
    from rig.demo import run_demo

    try:
        with fresh_output(out):
            try:
                report = run_demo(episodes=o.episodes, out=out, start_seed=o.start_seed, policy=o.policy,
                                  segmenter=o.segmenter, mode=o.mode)
            except ModelError as exc:
                raise CliError(str(exc)) from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    write_json(report, o.json or str(Path(o.out) / "report.json"))
    return 0


def cmd_bench(o: BenchOptions) -> int:
    output_file(o.json, "--json")
    need_sim()
    from controller.runtime import ModelError

    if o.what == "inference":
        from rig.bench import bench_inference

        write_json(bench_inference(o.n), o.json)
        return 0
    if o.what == "perception":
        from sim.perception_eval import bench_perception

        seed_list = seeds(o.seeds or "1000000:200")
        try:
            model = segmenter_model(o.model) if o.mask_source == "segmenter" else Path("-")
            res = bench_perception(seed_list, model, mask_source=o.mask_source, tier=o.tier or "simple")
        except (ValueError, ModelError) as exc:
            raise CliError(str(exc)) from None
        write_json(res, o.json)
        return 0
    if o.what == "env":
        from sim.env_bench import bench_env

        tiers = (o.tier or ",".join(TIERS)).split(",")
        unknown = [t for t in tiers if t not in TIERS]
        if unknown:
            raise CliError(f"--tier: unknown tier {unknown[0]!r}: choose from {', '.join(TIERS)}")
        write_json(bench_env(tiers, seeds(o.seeds or "1000000:5"), steps=o.steps, progress=True), o.json)
        return 0
    if o.what == "calibration":
        from rig.bench_calibration import bench_calibration

        arms = ("left", "right") if o.arm == "both" else (o.arm,)
        write_json(bench_calibration(seeds(o.seeds or "0:10", allow_training=True), arms=arms, poses=o.poses), o.json)
        return 0
    return _bench_hil(o)


def _bench_hil(o: BenchOptions) -> int:
    from controller.runtime import ModelError, OnnxPolicy
    from rig.bench_hil import bench_hil, soak
    from sim import MODELS

    # every path absolute: the rig and the service run as child processes, maybe elsewhere
    out = output_dir(o.out, "--out").resolve()
    policy = (Path(o.policy) if o.policy else MODELS / "policy-decoupled.onnx").resolve()
    seg = None if o.mask_source == "truth" else segmenter_model(o.model).resolve()
    try:
        OnnxPolicy(policy)  # refuse a bad model before starting processes
    except ModelError as exc:
        raise CliError(str(exc)) from None
    if o.what == "truss":
        from rig.bench_truss import bench_truss

        tier = o.tier or "greenhouse"
        if tier not in TIERS:
            raise CliError(f"--tier: unknown tier {tier!r}: choose from {', '.join(TIERS)}")
        res = bench_truss(seeds(o.seeds or "1000000:20"), out, policy, seg, tier=tier, order=o.order,
                          stabilize=o.stabilize, return_speed_deg_s=o.return_speed_deg_s,
                          home_speed_deg_s=o.home_speed_deg_s, look_ahead=o.look_ahead,
                          route=o.route, policy_steps_per_cycle=o.policy_steps_per_cycle, preshape=o.preshape,
                          hold_first=o.hold_first)
        write_json(res, o.json or str(out / "truss.json"))
        return 0
    if o.what == "hil" and (o.perturb_camera_mm > 0 or o.perception_noise_mm is not None):
        if o.seeds and o.episodes:
            raise CliError("give --seeds or --episodes, not both")
        from rig.bench_camera import bench_camera_error

        text = o.perception_noise_mm or "0"
        noise = floats(text, len(text.split(",")), "--perception-noise-mm")
        if min(noise) < 0 or max(noise) > 100:
            raise CliError(f"--perception-noise-mm must lie within [0, 100] mm, got {text!r}")
        res = bench_camera_error(seeds(o.seeds or f"1000000:{o.episodes or 20}"), out, policy, seg,
                                 o.perturb_camera_mm, noise, calibrate=o.calibrate, stabilize=o.stabilize,
                                 track=o.track)
        write_json(res, o.json or str(out / "hil-camera.json"))
        return 0
    if o.what == "dashboard":
        if o.seeds and o.episodes:
            raise CliError("give --seeds or --episodes, not both")
        from rig.bench_dashboard import bench_dashboard

        res = bench_dashboard(seeds(o.seeds or f"1000000:{o.episodes or 8}"), out, policy, seg, flood_rate=o.flood_rate)
        write_json(res, o.json or str(out / "dashboard.json"))
        return 0
    if o.what == "hil":
        if o.seeds and o.episodes:
            raise CliError("give --seeds or --episodes, not both")
        tier = o.tier or "simple"
        if tier not in TIERS:
            raise CliError(f"--tier: unknown tier {tier!r}: choose from {', '.join(TIERS)}")
        try:
            loads = tuple(int(x) for x in o.loads.split(","))
        except ValueError:
            raise CliError(f"--loads: comma-separated whole numbers, got {o.loads!r}") from None
        if not loads or min(loads) < 0 or max(loads) > 16:
            raise CliError(f"--loads: each between 0 and 16, got {o.loads!r}")
        res = bench_hil(seeds(o.seeds or f"1000000:{o.episodes or 20}"), out, policy, seg, stabilize=o.stabilize,
                        tier=tier, track=o.track, loads=loads, route=o.route)
    else:
        res = soak(o.minutes, out, policy, seg)
    write_json(res, o.json or str(out / f"{o.what}.json"))
    return 0


def register(sub) -> None:
    command(sub, "bench", "benchmarks: print and write JSON", BenchOptions, cmd_bench)
    command(sub, "demo", "the main job: harvest simulated scenes and write a report", DemoOptions, cmd_demo)
