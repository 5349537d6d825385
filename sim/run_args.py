"""The settings of the training runs, declared once: `harvest train` and `harvest train-seg` take
their flags from these dataclasses, runs write them to `train_args.json` / `args.json`, and model
cards carry the command that reproduces them. Light: no torch, no simulator."""

from __future__ import annotations

from dataclasses import dataclass, fields

from controller.observation import LAYOUTS
from controller.options import option
from sim.scene import TIERS

#: training recipes: a network size (`net`, sim.networks.PRESETS) and the settings that differ
#: from TrainArgs' defaults. `shipped` reproduces models/policy-*.onnx (see their cards).
RECIPES: dict[str, dict] = {
    "cpu": {"net": "cpu"},
    "paper": {"net": "paper"},
    #: the goal hint's demonstrations and DAgger labels, SAC+BC on greenhouse scenes (the v11 policies)
    "goal": {"net": "cpu", "steps": 30_000, "eval_every": 5_000, "dagger_rounds": 4, "actor_lr": 3e-5,
             "ent_fixed": 0.005, "bc_replay": True, "layout": "goal", "tier": "greenhouse", "scene_pool": 300,
             "demo_source": "goal"},
    #: the `goal` recipe on the `obstacle` observation, with the Q-filtered BC term (the critic may
    #: overrule the teacher) and a heavier SAC term
    "obstacle": {"net": "cpu", "steps": 60_000, "eval_every": 10_000, "dagger_rounds": 4, "actor_lr": 3e-5,
                 "ent_fixed": 0.005, "bc_replay": True, "layout": "obstacle", "tier": "greenhouse",
                 "scene_pool": 300, "demo_source": "goal", "bc_filter": True, "bc_alpha": 0.1},
    #: residual SAC on the goal hint (`--residual`): the actor learns a correction, initialised at
    #: none; the BC term pulls the correction to zero where the critic does not prefer it (Q filter)
    "residual": {"net": "cpu", "steps": 60_000, "eval_every": 5_000, "layout": "obstacle", "tier": "greenhouse",
                 "scene_pool": 300, "demo_source": "goal", "residual": 0.5, "dagger_rounds": 0, "bc_replay": True,
                 "bc_filter": True, "bc_alpha": 0.5, "ent_fixed": 0.005, "actor_lr": 1e-4},
}
#: the `goal` recipe with the goal hint routed round the plant (`controller.route`): the teacher,
#: the demonstrations and the observation's gap follow the route's waypoints (the v15 policies)
RECIPES["routed"] = {**RECIPES["goal"], "route": True}
RECIPES["shipped"] = RECIPES["routed"]  # the recipe of the policies in models/
ARCHS = ("decoupled", "mlp")


@dataclass
class TrainArgs:
    """Every setting of one training run: `harvest train`'s options, `train_args.json` and the
    model card's command all come from these fields."""

    arch: str = option("decoupled", "policy network: the paper's task-decoupled network or the MLP baseline",
                    choices=ARCHS)
    preset: str = option("cpu", "training recipe (network size and the settings below); "
                      "shipped = the recipe of the shipped policies", choices=tuple(RECIPES))
    layout: str = option("relative", "observation layout", choices=LAYOUTS)
    tier: str = option("simple", "scene tier of the training and validation scenes", choices=TIERS)
    scene_pool: int = option(0, "train on the first N training scenes of the tier, sampled once and kept on disk "
                             "(0: any training seed; a greenhouse scene costs seconds to sample)", min=0)
    seed: int = option(0, "random seed of the run", min=0)
    steps: int = option(1_000_000, "SAC environment steps in total", min=1)
    resume: bool = option(False, "continue the run's latest checkpoint")
    runs: str = option("runs", "folder that holds the run folders")
    n_envs: int = option(2, "parallel environments", min=1)
    demos: int = option(200, "demonstration episodes put in the replay buffer before learning", min=0)
    eval_every: int = option(20_000, "environment steps between validation runs", min=1)
    eval_episodes: int = option(50, "validation scenes per evaluation", min=1)
    checkpoint_every: int = option(10_000, "environment steps between checkpoints", min=1)
    robust: bool = option(True, "sensing/actuation randomisation (sim/env.py RobustConfig.training)",
                       flag="--no-robust")
    learning_rate: float = option(5e-4, "learning rate of actor, critic and entropy coefficient", min=0.0)
    batch_size: int = option(128, "SAC batch size", min=1)
    buffer_size: int = option(1_000_000, "replay buffer capacity (transitions)", min=1000)
    gradient_steps: int = option(1, "gradient steps per environment step", min=1)
    threads: int = option(1, "torch intra-op threads", min=1)
    demo_source: str = option("hint", "the expert of the demonstrations and DAgger labels: the IK hint, the goal "
                              "hint (--layout goal: joint line to the pre-grasp, then the IK hint), or the scene's "
                              "straight approach (the sampler's IK path, followed from any state)",
                           choices=("hint", "goal", "plan"))
    bc_steps: int = option(15_000, "behaviour-cloning updates of the actor before SAC (0: none)", min=0)
    critic_warmup: int = option(10_000, "environment steps with the actor frozen while the critic learns", min=0)
    ent_init: float = option(0.02, "initial entropy coefficient (auto-tuned afterwards)", min=0.0)
    bc_alpha: float = option(0.05, "weight of the |Q|-normalised SAC actor loss against the BC term", min=0.0)
    actor_lr: float | None = option(None, "actor learning rate after the critic warm-up (default: --learning-rate)",
                                 min=0.0)
    bc_replay: bool = option(False, "SAC+BC: the BC term also on each SAC batch, labelled by the scripted action in "
                          "its observations (the goal hint with --demo-source goal, else the IK hint)")
    residual: float = option(0.0, "residual policy: the actor learns a correction on the goal hint, executed as "
                             "clip(goal hint + RESIDUAL × correction) (0: a plain policy; needs --demo-source goal)",
                             min=0.0, max=1.0)
    bc_filter: bool = option(False, "Q-filtered BC: the BC term only where the critic rates the teacher's action at "
                          "least as high as the actor's (the teacher starts the policy but does not cap it)")
    bc_filter_margin: float = option(1.0, "reward units by which the actor's action must beat the teacher's before "
                                  "--bc-filter drops the BC term there", min=0.0)
    ent_fixed: float | None = option(None, "fixed entropy coefficient (default: auto-tuned from --ent-init)", min=0.0)
    dagger_rounds: int = option(0, "DAgger rounds after behaviour cloning (0: none)", min=0)
    dagger_episodes: int = option(100, "learner episodes per DAgger round", min=1)
    route: bool = option(False, "the goal hint goes round the plant the look's depth cloud shows "
                         "(controller.route), in training and validation alike (needs --layout goal or obstacle)")

    @property
    def run_name(self) -> str:
        tier = "" if self.tier == "simple" else f"-{self.tier}"
        return f"{self.arch}-{self.preset}-{self.layout}{tier}-s{self.seed}"

    @property
    def net(self) -> str:
        """The network size (sim.networks.PRESETS) of this run's recipe."""
        return RECIPES[self.preset]["net"]

    @classmethod
    def from_preset(cls, preset: str = "cpu", **given) -> "TrainArgs":
        """The recipe's settings, overridden by the options `given` explicitly."""
        if preset not in RECIPES:
            raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(RECIPES)}")
        recipe = {k: v for k, v in RECIPES[preset].items() if k != "net"}
        return cls(**{**recipe, **given, "preset": preset})


def train_command(a: dict) -> str:
    """The `harvest train` command line that reproduces a run from its train_args.json: the
    recipe, plus every option that differs from it."""
    preset = a.get("preset", "cpu")
    base = TrainArgs.from_preset(preset) if preset in RECIPES else TrainArgs()
    parts = ["harvest train", f"--arch {a['arch']}", f"--preset {preset}", f"--seed {a['seed']}"]
    for f in fields(TrainArgs):
        if f.name in ("arch", "preset", "seed", "resume", "runs") or f.name not in a:
            continue
        if a[f.name] == getattr(base, f.name):
            continue
        flag = f.metadata.get("flag", "--" + f.name.replace("_", "-"))
        if isinstance(a[f.name], bool):
            if a[f.name] != (flag.startswith("--no-")):
                parts.append(flag)
        elif a[f.name] is not None:
            parts.append(f"{flag} {a[f.name]}")
    return " ".join(parts)


@dataclass
class SegArgs:
    """Every setting of one segmenter run (`harvest train-seg`)."""

    data: tuple[str, ...] = option(("synthetic:data/frames",), "synthetic:DIR or real:DIR[:FORMAT], repeatable",
                                   cli=False)
    run: str = option("runs/segmenter", "run folder (checkpoints, metrics.csv, curves.png)")
    epochs: int = option(14, "training epochs", min=1)
    steps_per_epoch: int = option(200, "training steps between validations and checkpoints", min=1)
    batch: int = option(12, "samples per batch", min=1)
    crop: tuple[int, int] = (192, 224)  # h, w of the training crops (px at the working size)
    lr: float = option(3e-3, "peak learning rate", above=0.0)
    width: int = option(16, "channels of the first encoder stage", min=4)
    arch: str = option("v2", "network layout: v2 projects before upsampling; v1 is the earlier layout",
                       choices=("v1", "v2"))
    seed: int = option(0, "random seed", min=0)
    threads: int = option(2, "torch threads", min=1)
    resume: bool = option(False, "continue the run's latest checkpoint")
    init: str | None = option(None, "start from this checkpoint's weights (e.g. a synthetic-only run's last.pt)")
    real_share: float = option(0.4, "share of each batch drawn from real photos (when given)", min=0.0, max=1.0)
    val_share: float = option(0.2, "share of each photo set held out for validation", above=0.0, max=0.9)
    depth_drop: float = option(0.5, "probability of training a rendered sample without its depth", min=0.0, max=1.0)
    heads_only: bool = option(False, "train only the ripeness and core heads (the rest of --init stays as it is)")
    class_weights: tuple[float, float, float] = (1.0, 2.0, 4.0)
