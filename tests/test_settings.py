"""One source per setting: options from dataclasses, the shipped training recipe as a preset,
safety limits from the config schema, and a config that must agree with the policy card."""

from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from controller.config import defaults, load_config, policy_mismatches
from controller.options import OptionError, add_options, from_namespace, given, option
from controller.safety import SafetyGuard, SafetyLimits
from harvest.cli import build_parser, main
from sim.run_args import RECIPES, TrainArgs, train_command

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "models"


@dataclasses.dataclass
class Probe:
    count: int = option(3, "how many", min=1, max=10)
    rate: float = option(1.0, "how fast", above=0.0)
    label: str | None = option(None, "a name")
    loud: bool = option(False, "a switch")
    quiet: bool = option(True, "an inverted switch", flag="--no-quiet")


def parse(*argv: str) -> Probe:
    import argparse

    p = argparse.ArgumentParser()
    add_options(p, Probe)
    return from_namespace(Probe, p.parse_args(list(argv)))


def test_options_come_typed_from_the_dataclass():
    assert parse() == Probe()
    assert parse("--count", "7", "--rate", "0.5", "--label", "x", "--loud", "--no-quiet") == Probe(7, 0.5, "x", True, False)


@pytest.mark.parametrize("argv, message", [
    (("--count", "abc"), "--count must be an integer"), (("--count", "0"), "--count must be >= 1"),
    (("--count", "11"), "--count must be <= 10"), (("--rate", "nan"), "--rate must be a finite number"),
    (("--rate", "0"), "--rate must be > 0"), (("--rate", "1e400"), "--rate must be a finite number")])
def test_bad_option_values_name_the_flag(argv, message):
    with pytest.raises(OptionError, match=message):
        parse(*argv)


@pytest.mark.parametrize("argv", [["train", "--bc-alpha", "abc"], ["train", "--bc-alpha", "nan"],
                                  ["train", "--actor-lr", "x"], ["train", "--ent-fixed", "-1"],
                                  ["eval", "--seeds", "1000000:99999999999"], ["demo", "--episodes", "99999999999"],
                                  ["eval", "--target-noise-mm", "inf"], ["eval", "--seeds", "2147483000:1000"]])
def test_the_cli_refuses_bad_values_in_one_line(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"harvest {argv[0]}: error:"), err


def card_args(card: Path) -> TrainArgs:
    """The TrainArgs the card's recorded command line resolves to."""
    argv = shlex.split(json.loads(card.read_text())["trained"]["command"])[1:]
    ns = build_parser().parse_args(argv)
    picked = given(TrainArgs, ns)
    return TrainArgs.from_preset(picked.pop("preset", "cpu"), **picked)


@pytest.mark.parametrize("arch", ["decoupled", "mlp"])
def test_the_shipped_preset_is_the_recipe_of_the_shipped_policy(arch):
    shipped = card_args(MODELS / f"policy-{arch}.json")
    preset = TrainArgs.from_preset("shipped", arch=arch)
    differ = {f.name for f in dataclasses.fields(TrainArgs)
              if getattr(shipped, f.name) != getattr(preset, f.name)}
    assert differ <= {"preset"}  # the card may say "cpu + flags" where the preset says "shipped"
    assert shipped.net == preset.net == "cpu"
    assert train_command(dataclasses.asdict(preset)) == f"harvest train --arch {arch} --preset shipped --seed 0"


def test_train_command_round_trips_through_the_parser():
    a = TrainArgs.from_preset("paper", seed=3, steps=1234, bc_replay=True, robust=False, actor_lr=1e-4)
    argv = shlex.split(train_command(dataclasses.asdict(a)))[1:]
    ns = build_parser().parse_args(argv)
    picked = given(TrainArgs, ns)
    assert TrainArgs.from_preset(picked.pop("preset"), **picked) == a
    assert set(RECIPES) >= {"cpu", "paper", "shipped"}


def test_safety_limits_come_from_the_config_schema():
    assert SafetyLimits() == SafetyLimits.from_config(defaults()["safety"])
    from controller.harvester import HarvestConfig

    assert HarvestConfig().safety == SafetyLimits()  # the robot's limits unless a rig says otherwise
    from rig.hil import HIL_SAFETY, hil_harvest_config

    hil = hil_harvest_config().safety
    assert hil != SafetyLimits() and hil.max_state_age == HIL_SAFETY["max_state_age_s"]
    assert hil.step_bound == SafetyLimits().step_bound  # only the timing limits are looser


def test_training_and_the_robot_keep_the_same_joint_margin():
    from sim.env import DualArmHarvestEnv

    env = DualArmHarvestEnv()
    guard = SafetyGuard()
    try:
        assert np.allclose(env.lower, guard.lower) and np.allclose(env.upper, guard.upper)
    finally:
        env.close()


def shipped_fingerprint() -> dict:
    from controller.runtime import OnnxPolicy

    return OnnxPolicy(MODELS / "policy-decoupled.onnx").fingerprint


def test_the_default_config_agrees_with_the_shipped_policy():
    assert policy_mismatches(defaults(), shipped_fingerprint()) == []


@pytest.mark.parametrize("section, key, value, named", [("rates", "loop_hz", 60.0, "rates.loop_hz"),
                                                        ("safety", "max_joint_step_deg", 2.0,
                                                         "safety.max_joint_step_deg")])
def test_a_config_that_disagrees_with_the_policy_is_refused(tmp_path, capsys, section, key, value, named):
    cfg = defaults()
    cfg[section][key] = value
    problems = policy_mismatches(cfg, shipped_fingerprint())
    assert len(problems) == 1 and problems[0].startswith(named)
    path = tmp_path / "harvester.toml"
    path.write_text(f'[models]\npolicy = "{MODELS / "policy-decoupled.onnx"}"\n[{section}]\n{key} = {value}\n')
    load_config(path)  # valid on its own
    assert main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err


def test_config_check_refuses_a_tampered_policy(tmp_path, capsys):
    import shutil

    for name in ("policy-decoupled.onnx", "policy-decoupled.json"):
        shutil.copy(MODELS / name, tmp_path / name)
    blob = bytearray((tmp_path / "policy-decoupled.onnx").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (tmp_path / "policy-decoupled.onnx").write_bytes(bytes(blob))
    path = tmp_path / "harvester.toml"
    path.write_text(f'[models]\npolicy = "{tmp_path / "policy-decoupled.onnx"}"\n')
    assert main(["config", "check", str(path)]) == 2
    assert "SHA-256" in capsys.readouterr().err



def test_the_harvest_config_defaults_are_the_schemas():
    """A harvester made without the service (the rig, the demo) decides as the service would."""
    import math

    from controller.harvester import HarvestConfig

    h, hc = defaults()["harvest"], HarvestConfig()
    assert hc.pick == tuple(h["pick"]) and hc.stabilize == h["stabilize"] and hc.look_ahead == h["look_ahead"]
    assert hc.route == h["route"]
    assert hc.ripe_min_probability == h["ripe_min_probability"] and hc.truss_order == h["truss_order"]
    assert (hc.truss_max_fruits, hc.truss_max_failures, hc.truss_first_tries, hc.truss_fruit_tries) == (
        h["truss_max_fruits"], h["truss_max_failures"], h["truss_first_tries"], h["truss_fruit_tries"])
    assert math.isclose(hc.return_speed, math.radians(h["return_speed_deg_s"]))
    assert math.isclose(hc.home_speed, math.radians(h["home_speed_deg_s"]))
    assert hc.hold_first == h["hold_first"] and hc.preshape_jaws == h["preshape_jaws"]
