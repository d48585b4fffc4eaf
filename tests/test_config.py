"""Tests of conf/ and risk_control.config: every group option composes and instantiates,
the system configs list every constructor argument at its default, interpolations hold,
and validate() rejects each bad value with a one-line message naming the key and the range.

The configs are the real ones in conf/, composed with Hydra's compose API
(lightning-hydra-template style); nothing is simulated here.
"""
import inspect
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from risk_control import risk as risk_module
from risk_control.config import (ConfigError, build_optimizer, build_parts, build_risk, build_system,
                                 register_resolvers, run_token, validate, validate_evaluation)
from risk_control.systems import SYSTEMS, System

CONF = Path(__file__).resolve().parents[1] / "conf"
register_resolvers()


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def _compose(overrides=(), name="train", hydra_node=False):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(name, overrides=["output_dir=/tmp/unused", *overrides], return_hydra_config=hydra_node)


def test_groups_have_the_documented_options():
    """The option names the README documents exist, and nothing else hides in the groups."""
    assert _options("system") == ["astrobee", "unicycle"]
    assert _options("risk") == ["cvar", "expectation", "mean_cvar", "semideviation", "worst_case"]
    assert _options("optimizer") == ["adam", "sgd"]
    assert _options("experiment") == ["astrobee_cvar", "unicycle_cvar"]
    for group in ("algorithm", "scenarios", "logging"):
        assert _options(group), group


@pytest.mark.parametrize("option", ["unicycle", "astrobee"])
def test_system_config_lists_every_constructor_argument_at_its_default(option):
    """conf/system/<option>.yaml names every keyword of the class's __init__ with the SPEC §5 default
    (the signature is the known answer), so users see every knob; it instantiates that class."""
    cls = SYSTEMS[option]
    node = _compose([f"system={option}"]).system
    params = {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items() if k != "self"}
    listed = {k: v for k, v in OmegaConf.to_container(node).items() if k != "_target_"}
    assert set(listed) == set(params)
    as_plain = lambda v: [as_plain(x) for x in v] if isinstance(v, (list, tuple)) else v  # noqa: E731
    for key, default in params.items():
        assert as_plain(listed[key]) == as_plain(default), key
    system = instantiate(node)
    assert isinstance(system, cls) and system.name == option


@pytest.mark.parametrize("option", _options("risk"))
def test_every_risk_option_instantiates_its_registered_class(option):
    """risk=<option> builds the class risk.REGISTRY holds under that name (option name = risk name)."""
    risk = build_risk(_compose([f"risk={option}"]).risk)
    assert type(risk) is risk_module.REGISTRY[option]


def test_cvar_default_alpha_and_override():
    """The CVaR option defaults to α = 0.05 (the paper's tightest level) and risk.alpha overrides it."""
    assert build_risk(_compose().risk).alpha == 0.05
    assert build_risk(_compose(["risk.alpha=0.2"]).risk).alpha == 0.2


@pytest.mark.parametrize("option,cls", [("sgd", torch.optim.SGD), ("adam", torch.optim.Adam)])
def test_optimizer_options_are_partials_with_lr_eta(option, cls):
    """optimizer=<option> is a partial (params -> optimizer) whose lr is algorithm.eta by interpolation."""
    cfg = _compose([f"optimizer={option}", "algorithm.eta=0.125"])  # 0.125: exact in binary
    optimizer = build_optimizer(cfg.optimizer)([torch.zeros(2, requires_grad=True)])
    assert type(optimizer) is cls
    assert optimizer.param_groups[0]["lr"] == 0.125


@pytest.mark.parametrize("experiment,system", [("unicycle_cvar", "unicycle"), ("astrobee_cvar", "astrobee")])
def test_experiment_presets_compose_validate_and_build(experiment, system):
    """experiment=<preset> switches the system group and gives a valid config whose parts build."""
    cfg = _compose([f"experiment={experiment}"])
    validate(cfg)
    parts = build_parts(cfg)
    assert parts.system.name == system and parts.train_system.dtype == torch.float32
    assert parts.risk.alpha == 0.05


def test_default_config_validates_and_builds_float64_and_run_dtype_systems():
    """The default composes and validates; the reference system is float64/CPU, the training one float32."""
    cfg = _compose()
    validate(cfg)
    parts = build_parts(cfg)
    assert parts.system.dtype == torch.float64 and parts.system.device.type == "cpu"
    assert parts.train_system.dtype == torch.float32
    assert isinstance(parts.system, System) and parts.system.steps == cfg.system.steps


def test_hydra_overrides_compose_as_users_expect():
    """The README's override examples compose to the values they name."""
    cfg = _compose(["system=astrobee", "risk=cvar", "risk.alpha=0.05", "algorithm.gamma=1e-8"])
    assert cfg.system._target_.endswith("Astrobee") and cfg.algorithm.gamma == 1e-8
    validate(cfg)


def test_run_directories_are_unique_per_process_and_name_the_choices():
    """hydra.run.dir names system and risk and ends with the per-process token; the token is drawn once."""
    cfg = _compose(["system=astrobee", "risk=expectation"], hydra_node=True)
    run_dir = cfg.hydra.run.dir
    assert run_dir.startswith("outputs/train/") and "_astrobee_expectation_" in run_dir
    assert run_dir.endswith(run_token()) and run_token() == run_token()
    assert cfg.hydra.sweep.dir.startswith("outputs/multirun/")
    assert "${hydra.job.num}" in OmegaConf.to_container(cfg.hydra.sweep)["subdir"]


def test_evaluate_config_composes_with_optional_system_check():
    """conf/evaluate.yaml composes without a system; system=astrobee fills the optional group."""
    cfg = _compose(["checkpoint=some/run"], name="evaluate")
    assert cfg.get("system") is None and cfg.n_paths == 1_000_000
    validate_evaluation(cfg)
    cfg = _compose(["checkpoint=some/run", "system=astrobee"], name="evaluate")
    assert build_system(cfg.system).name == "astrobee"


# Each bad value, the key it must name and a piece of the expected range it must state.
BAD_TRAIN = [
    ("risk.alpha=1.5", "risk.alpha=1.5", "(0, 1]"),
    ("risk.alpha=0", "risk.alpha=0", "(0, 1]"),
    ("scenarios.n_paths=-3", "scenarios.n_paths=-3", "positive integer"),
    ("scenarios.n_paths=0", "scenarios.n_paths=0", "positive integer"),
    ("scenarios.n_paths=abc", "scenarios.n_paths='abc'", "positive integer"),
    ("system.steps=0", "system.steps=0", "positive integer"),
    ("algorithm.eta=-0.1", "algorithm.eta=-0.1", "[0, inf)"),
    ("algorithm.beta=-1", "algorithm.beta=-1", "[0, inf)"),
    ("algorithm.gamma=-1e-3", "algorithm.gamma=-0.001", "[0, inf)"),
    ("algorithm.iterations=-1", "algorithm.iterations=-1", ">= 0"),
    ("algorithm.engine=magic", "algorithm.engine='magic'", "reverse, pathwise"),
    ("algorithm.chunk_size=0", "algorithm.chunk_size=0", "positive integer or null"),
    ("scenarios.dtype=float16", "scenarios.dtype='float16'", "float32, float64"),
    ("scenarios.device=tpu", "scenarios.device='tpu'", "cpu, cuda, auto"),
    ("scenarios.scheme=rk4", "scenarios.scheme='rk4'", "euler, milstein"),
    ("scenarios.seed=-1", "scenarios.seed=-1", ">= 0"),
    ("logging.interval=0", "logging.interval=0", "positive integer"),
    ("reference.continuation=[0,0.5]", "reference.continuation=[0, 0.5]", "ending at 1.0"),
    ("system.noise_scale=[1,2]", "system:", "noise_scale"),  # caught by the constructor, group named
    ("risk=mean_cvar risk.weight=2", "risk.weight=2", "[0, 1]"),
    ("risk=semideviation risk.c=-0.5", "risk.c=-0.5", "[0, 1]"),
]


@pytest.mark.parametrize("override,key,expected", BAD_TRAIN, ids=[b[0] for b in BAD_TRAIN])
def test_validate_rejects_bad_training_values_in_one_line(override, key, expected):
    """validate() raises ConfigError whose single line names the key=value and the expected range."""
    cfg = _compose(override.split())
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    message = str(info.value)
    assert "\n" not in message and key in message and expected in message, message


def test_validate_rejects_cuda_when_absent():
    """device=cuda on a machine without CUDA is refused up front, naming the key."""
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(ConfigError, match="scenarios.device=cuda"):
        validate(_compose(["scenarios.device=cuda"]))


BAD_EVAL = [
    ([], "checkpoint is missing"),
    (["checkpoint=a", "n_paths=5"], "n_paths=5 must be an integer >= 20"),
    (["checkpoint=a", "seed=-2"], "seed=-2"),
    (["checkpoint=a", "chunk_size=0"], "chunk_size=0"),
    (["checkpoint=a", "inflations=[-0.1]"], "inflations=[-0.1]"),
    (["checkpoints=[a,b]", "labels=[x]"], "labels has 1 entries; expected one per checkpoint (2)"),
    (["checkpoint=a", "dtype=int8"], "dtype='int8'"),
]


@pytest.mark.parametrize("overrides,expected", BAD_EVAL, ids=[" ".join(b[0]) or "none" for b in BAD_EVAL])
def test_validate_evaluation_rejects_bad_values(overrides, expected):
    """validate_evaluation() raises a one-line ConfigError naming the key and the range."""
    with pytest.raises(ConfigError) as info:
        validate_evaluation(_compose(overrides, name="evaluate"))
    assert expected in str(info.value) and "\n" not in str(info.value)


def test_config_error_is_a_value_error():
    """Callers that catch ValueError (the library's convention for bad input) also catch ConfigError."""
    assert issubclass(ConfigError, ValueError)
