"""``train --env patient`` (the muscle-driven patient) without training: its flags become the env's population
and reward, bad values exit 2 in one line; and ``benchmarks/patient.py``'s bad flags."""

import importlib.util
from pathlib import Path

import pytest

from elbow_jax.cli import train as train_cli
from elbow_jax.env.human_exo import HumanExoParams, reward_weights

ROOT = Path(__file__).resolve().parents[1]


def _resolve(argv, tmp_path):
    parser = train_cli.build_parser()
    return train_cli.resolve(parser.parse_args([*argv, "--out", str(tmp_path / "run")]), parser)


def test_patient_flags_set_the_population_and_the_reward(tmp_path):
    spec = _resolve(["--agent", "apg", "--env", "patient", "--patient-mas", "2:3", "--patient-strength", "0.5",
                     "--patient-intent", "cooperative", "--reward", "assist", "--reward-band", "0.04",
                     "--beta", "0.002"], tmp_path)
    env = spec["hparams"].env
    assert isinstance(env, HumanExoParams) and spec["config"].env == "patient"
    pop = env.population
    assert (pop.mas_low, pop.mas_high, pop.strength_low, pop.strength_high) == (2.0, 3.0, 0.5, 0.5)
    assert pop.intent_low == pop.intent_high == 1.0 and pop.intent_offset_low_rad == 0.0
    preset = reward_weights("assist", 0.04)
    assert float(env.alpha_band) == preset["alpha_band"] and float(env.beta_power) == preset["beta_power"]
    assert float(env.band_rad) == 0.04 and float(env.alpha) == 0.0
    assert float(env.beta) == 0.002  # an explicit --beta overrides the preset's


def test_patient_defaults_are_the_env_defaults(tmp_path):
    env = _resolve(["--agent", "apg", "--env", "patient"], tmp_path)["hparams"].env
    default = HumanExoParams()
    assert float(env.alpha) == 1.0 and float(env.gamma_interaction) == 0.0 and float(env.dt) == default.dt
    assert (env.population.mas_low, env.population.mas_high, env.population.intent_high) == (0.0, 3.0, 0.0)


@pytest.mark.parametrize("argv, needle", [
    (["--env", "patient", "--patient-mas", "4"], "--patient-mas"),
    (["--env", "patient", "--patient-mas", "3:2"], "LOW <= HIGH"),
    (["--env", "patient", "--patient-strength", "x"], "--patient-strength"),
    (["--env", "patient", "--reward", "fun"], "--reward"),
    (["--env", "patient", "--theta-desired", "1"], "does not apply to --env patient"),
    (["--env", "patient", "--task", "reaches"], "does not apply to --env patient"),
    (["--patient-mas", "2"], "does not apply to --env elbow"),
])
def test_bad_patient_flags_exit_2_with_one_line(argv, needle, tmp_path, capsys):
    assert train_cli.main(["--agent", "apg", *argv, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv", [["--seeds", "0"], ["--cells", "spasticity,nope"], ["--band", "-1"],
                                  ["--iterations", "x"], ["--bogus"]])
def test_the_patient_benchmark_rejects_bad_flags_with_one_line(argv, capsys):
    spec = importlib.util.spec_from_file_location("patient_benchmark", ROOT / "benchmarks" / "patient.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with pytest.raises(SystemExit) as exit_info:
        module.parse_args(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("patient.py: error:")
