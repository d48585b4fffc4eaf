"""Errors that help (issue 32, 3): a near miss gets "did you mean" and never a ``+``; a bare path
gets ``use checkpoint=<path>``; an unknown ``--option`` is one line, not argparse's usage;
``--version`` works; ``--help`` lists each key with its value, range and meaning. Each refusal
exits 1 with one line on stderr and no traceback."""
from __future__ import annotations

import subprocess
import sys

import pytest

from risk_control.cli.arguments import StartupErrors, check_arguments, closest_key, flags_first
from risk_control.config.schema import EVALUATE_SCHEMA, EXPORT_SCHEMA, TRAIN_SCHEMA
from risk_control.cli.help import yaml_comments

HINT = "\nSet the environment variable HYDRA_FULL_ERROR=1 for a complete stack trace.\n"


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "risk_control", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=180)


def _one_line(out) -> str:
    err = out.stderr.strip()
    assert out.returncode == 1, (out.returncode, out.stdout, out.stderr)
    assert len(err.splitlines()) == 1 and "Traceback" not in out.stdout + out.stderr, err
    return err


@pytest.mark.parametrize("key,meant", [
    ("risk.alpah", "risk.alpha"), ("algorithm.etaa", "algorithm.eta"), ("algorithm.stopping.windw",
                                                                         "algorithm.stopping.window"),
    ("seed", "scenarios.seed"), ("sytem", "system"), ("system.speeed", "system.speed"),
    ("scenarios.n_path", "scenarios.n_paths"),
])
def test_a_near_miss_names_the_key_it_meant(key, meant):
    assert closest_key(key, TRAIN_SCHEMA) == meant
    assert closest_key("completely_unrelated", TRAIN_SCHEMA) is None
    assert closest_key("n_path", EVALUATE_SCHEMA) == "n_paths"


def test_hydras_struct_error_becomes_did_you_mean_without_a_plus():
    struct = ("Could not override 'risk.alpah'.\nTo append to your config use +risk.alpah=0.1\n"
              "Key 'alpah' is not in struct\n    full_key: risk.alpah\n    object_type=dict" + HINT)
    line = StartupErrors(TRAIN_SCHEMA, ["risk.alpah=0.1"]).summary(struct)
    assert line.endswith("; did you mean risk.alpha=0.1?") and "+" not in line
    top = ("Could not override 'seed'.\nTo append to your config use +seed=3\nKey 'seed' is not in struct\n"
           "    full_key: seed\n    object_type=dict" + HINT)
    line = StartupErrors(TRAIN_SCHEMA, ["seed=3"]).summary(top)
    assert line.endswith("did you mean scenarios.seed=3?") and "+" not in line
    far = top.replace("seed", "zzzzqqq")
    assert "+" not in StartupErrors(TRAIN_SCHEMA, ["zzzzqqq=3"]).summary(far)  # the schema would refuse it anyway


def test_a_misspelled_choice_gets_the_closest_option():
    from risk_control.config.fields import Choice
    from risk_control.errors import ConfigError

    with pytest.raises(ConfigError, match=r"must be one of gda, ru, exact; did you mean algorithm.method=gda\?$"):
        Choice(("gda", "ru", "exact")).check("algorithm.method", "gdaa")
    with pytest.raises(ConfigError, match=r"must be one of gda, ru, exact$"):
        Choice(("gda", "ru", "exact")).check("algorithm.method", "zzzz")


def test_a_misspelled_group_option_gets_the_closest_option():
    missing = ("In 'train': Could not find 'system/unicycel'\n\nAvailable options in 'system':\n\tastrobee\n"
               "\tunicycle\nConfig search path:\n\tprovider=hydra, path=pkg://hydra.conf\n" + HINT)
    assert StartupErrors(TRAIN_SCHEMA, ["system=unicycel"]).summary(missing) == (
        "In 'train': Could not find 'system/unicycel' Available options in 'system': astrobee unicycle; "
        "did you mean system=unicycle?")


def test_arguments_hydra_would_answer_with_a_usage_or_an_exception(tmp_path):
    assert check_arguments("evaluate", ["outputs/train/2026/run"], EVALUATE_SCHEMA) == (
        "'outputs/train/2026/run' is not an override; for a checkpoint use checkpoint=outputs/train/2026/run")
    assert "use checkpoint='my run/final.pt'" in check_arguments("export", ["my run/final.pt"], EXPORT_SCHEMA)
    assert "use resume=runs/a" in check_arguments("train", ["runs/a"], TRAIN_SCHEMA)
    assert check_arguments("train", ["--system=astrobee"], TRAIN_SCHEMA).endswith("did you mean system=astrobee?")
    assert "did you mean --config-dir?" in check_arguments("train", ["--config_dir", "x"], TRAIN_SCHEMA)
    assert "did you mean system=<value>?" in check_arguments("train", ["sytem"], TRAIN_SCHEMA)
    for fine in (["--config-dir", "my_conf", "system=x", "-m", "risk.alpha=1,2"], ["--cfg", "job"],
                 ["--info", "searchpath"], ["--config-d=my_conf"], ["~risk.alpha"], ["-m"]):
        assert check_arguments("train", fine, TRAIN_SCHEMA) is None, fine
    assert flags_first(["system=x", "-m", "risk.alpha=1,2", "--config-dir", "d", "--cfg=job"]) == [
        "-m", "--config-dir", "d", "--cfg=job", "system=x", "risk.alpha=1,2"]


def test_the_command_line_refuses_in_one_line(tmp_path):
    line = _one_line(_cli("train", "risk.alpah=0.1", cwd=tmp_path))
    assert "did you mean risk.alpha=0.1?" in line and "+risk" not in line
    line = _one_line(_cli("evaluate", "outputs/train/x/run", cwd=tmp_path))
    assert line == ("error: 'outputs/train/x/run' is not an override; "
                    "for a checkpoint use checkpoint=outputs/train/x/run")
    line = _one_line(_cli("train", "--system", cwd=tmp_path))
    assert line.startswith("error: unknown option --system") and "did you mean system=" in line
    assert not (tmp_path / "outputs").exists()


def test_version(tmp_path):
    for args in (["--version"], ["train", "--version"]):
        out = _cli(*args, cwd=tmp_path)
        assert out.returncode == 0 and out.stdout.startswith("risk-control ") and "torch" in out.stdout, out


def test_help_lists_each_key_with_its_value_range_and_meaning(tmp_path):
    (tmp_path / "my_conf" / "system").mkdir(parents=True)
    (tmp_path / "my_conf" / "system" / "mine.yaml").write_text("_target_: risk_control.systems.Unicycle\n"
                                                                "steps: 30   # fewer grid steps\n")
    out = _cli("train", "--config-dir", "my_conf", "system=mine", "risk.alpha=0.2", "--help", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "system: astrobee, mine, unicycle" in text  # the user's own options are listed too
    lines = {line.split()[0]: line for line in text.splitlines() if line.startswith("  ") and "=" in line}
    assert "[a number in [0, 1e+30]]" in lines["algorithm.eta=0.1"] and "descent step" in lines["algorithm.eta=0.1"]
    assert "[a number in [1e-09, 1]]" in lines["risk.alpha=0.2"]  # the command line's value, the schema's range
    assert "fewer grid steps" in lines["system.steps=30"]
    assert "[one of gda, ru, exact]" in lines["algorithm.method=gda"]
    assert "$CONFIG" not in text and not any(key.startswith("hydra.") for key in lines) and len(lines) > 40
    sweep = _cli("train", "-m", "risk.alpha=0.2,1", "--help", cwd=tmp_path)  # one run's config, the default α
    assert sweep.returncode == 0 and "  risk.alpha=0.05 " in sweep.stdout, sweep.stderr


def test_yaml_comments_are_the_keys_meanings():
    text = ("# a header about the group\n_target_: x.Y\nalpha: 0.05     # the tail's mass\n"
            "n_paths: 4096    # N (a first line\n                 # and a second)\nschedule:   # the steps' factor\n"
            "  name: cosine\n  fraction: 0.2   # of the budget\n# threads: 1 is fastest\nnum_threads: 1\n"
            "discs:\n  - [1, 2, 3]\nafter: 1\n")
    assert yaml_comments(text) == {
        "_target_": "a header about the group", "alpha": "the tail's mass", "n_paths": "N (a first line and a second)",
        "schedule": "the steps' factor", "schedule.fraction": "of the budget", "num_threads": "threads: 1 is fastest"}
