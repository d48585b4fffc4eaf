"""Tests of conf/ and risk_control.config.compose: every group option composes and instantiates,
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
from risk_control.errors import ConfigError
from risk_control.config.builders import build_optimizer, build_parts, build_risk, build_system
from risk_control.config.resume import describe_changes, resume_changes
from risk_control.config.compose import register_resolvers, run_token, validate, validate_evaluation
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
    assert _options("experiment") == ["astrobee_cvar", "paper_gda", "unicycle_cvar"]
    for group in ("algorithm", "scenarios", "logging"):
        assert _options(group), group


@pytest.mark.parametrize("option", ["unicycle", "astrobee"])
def test_system_config_lists_every_constructor_argument_at_its_default(option):
    """conf/system/<option>.yaml names every keyword of the class's __init__ with the docs/method.md §5 default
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


def test_eta_feedforward_and_eta_gain_give_the_policy_groups_their_own_steps():
    """algorithm.eta_feedforward / eta_gain set the lr of v's and λ's optimizer groups (null: eta);
    a negative one is refused by name."""
    from risk_control.policy import Policy
    policy = Policy.zeros(4, 2, 3, 1.0)
    for overrides, expected in ((["algorithm.eta=0.125"], (0.125, 0.125)),
                                (["algorithm.eta=0.125", "algorithm.eta_feedforward=0", "algorithm.eta_gain=0.5"],
                                 (0.0, 0.5))):
        cfg = _compose(overrides)
        validate(cfg)
        groups = policy.parameter_groups(cfg.algorithm.eta_feedforward, cfg.algorithm.eta_gain)
        optimizer = build_optimizer(cfg.optimizer)(groups)
        assert [g["lr"] for g in optimizer.param_groups] == list(expected)
        assert optimizer.param_groups[0]["params"][0] is policy.feedforward
    with pytest.raises(ConfigError, match="eta_gain"):
        validate(_compose(["algorithm.eta_gain=-1"]))
    with pytest.raises(ValueError, match=r"lr_feedforward=-1\.0"):
        policy.parameter_groups(-1.0)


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
    ("risk.alpha=1.5", "risk.alpha=1.5", "[1e-09, 1]"),
    ("risk.alpha=0", "risk.alpha=0", "[1e-09, 1]"),
    ("scenarios.n_paths=-3", "scenarios.n_paths=-3", "positive integer"),
    ("scenarios.n_paths=0", "scenarios.n_paths=0", "positive integer"),
    ("scenarios.n_paths=abc", "scenarios.n_paths='abc'", "positive integer"),
    ("system.steps=0", "system.steps=0", "positive integer"),
    ("algorithm.eta=-0.1", "algorithm.eta=-0.1", "[0, 1e+30]"),
    ("algorithm.beta=-1", "algorithm.beta=-1", "[0, 1e+30]"),
    ("algorithm.gamma=-1e-3", "algorithm.gamma=-0.001", "[0, inf)"),
    ("algorithm.iterations=-1", "algorithm.iterations=-1", ">= 0"),
    ("algorithm.engine=magic", "algorithm.engine='magic'", "reverse, pathwise"),
    ("algorithm.chunk_size=0", "algorithm.chunk_size=0", "positive integer or null"),
    ("scenarios.dtype=float16", "scenarios.dtype='float16'", "float32, float64"),
    ("scenarios.device=tpu", "scenarios.device='tpu'", "cpu, cuda, auto"),
    ("scenarios.scheme=rk4", "scenarios.scheme='rk4'", "euler, milstein"),
    ("scenarios.seed=-1", "scenarios.seed=-1", "[0, 2^63 - 1]"),
    ("logging.interval=0", "logging.interval=0", "positive integer"),
    ("reference.continuation=[0,0.5]", "reference.continuation=[0, 0.5]", "ending at 1.0"),
    ("system.noise_scale=[1,2]", "system.noise_scale=[1, 2]", "a list of 3 numbers in [0, inf)"),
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


# ----------------------------------------------------------------------- the schema
def _leaves(value, prefix=""):
    """(full key, value) of every leaf of a plain config container."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, f"{prefix}{key}.")
    else:
        yield prefix[:-1], value


def _wrong_type(value):
    """A value of another type than ``value``: a number for a string, a list of mixed types for null
    (neither a string nor a number), else a string."""
    return 12345 if isinstance(value, str) else [1, "x"] if value is None else "oops"


TRAIN_VARIANTS = [["system=unicycle"], ["system=astrobee"], *[[f"risk={r}"] for r in _options("risk")],
                  ["optimizer=sgd"], ["optimizer=adam"]]


@pytest.mark.parametrize("overrides", TRAIN_VARIANTS, ids=[v[0] for v in TRAIN_VARIANTS])
def test_every_training_key_is_type_checked_naming_the_full_key(overrides):
    """Each option composes to a config the schema accepts (so it lists every key), and every
    leaf key set to a value of the wrong type is refused in one line that starts with the full
    key and the value: no key goes unchecked."""
    cfg = _compose(overrides)
    validate(cfg)
    for key, value in _leaves(OmegaConf.to_container(cfg, resolve=True)):
        if key.split(".")[-1] in ("_target_",):  # a class name: a wrong one is refused by import, below
            continue
        bad = cfg.copy()
        OmegaConf.update(bad, key, _wrong_type(value), merge=False)
        with pytest.raises(ConfigError) as info:
            validate(bad)
        message = str(info.value)
        assert message.startswith(f"{key}=") and "\n" not in message, (key, message)


def test_every_evaluation_key_is_type_checked_naming_the_full_key():
    """The same for conf/evaluate.yaml, with the optional system group filled in."""
    cfg = _compose(["checkpoint=run", "system=astrobee"], name="evaluate")
    validate_evaluation(cfg)
    for key, value in _leaves(OmegaConf.to_container(cfg, resolve=True)):
        if key.endswith("_target_"):
            continue
        bad = cfg.copy()
        OmegaConf.update(bad, key, _wrong_type(value), merge=False)
        with pytest.raises(ConfigError) as info:
            validate_evaluation(bad)
        assert str(info.value).startswith(f"{key}="), (key, str(info.value))


# Keys the schema does not know (added with +, which Hydra lets through), and what the message names.
UNKNOWN = [
    (["+algorithm.etaa=1"],
     "algorithm.etaa=1 is not a config key; algorithm has beta, beta_scale, chunk_size, engine, eta,"),
    (["+system.foo.bar=2"], "system.foo.bar=2 is not a config key; system (Unicycle) has control_limits, discs,"),
    (["+logging.intervall=3"], "logging.intervall=3 is not a config key; logging has checkpoint_every,"),
    (["risk=expectation", "+risk.alpha=0.1"], "risk.alpha=0.1 is not a config key; risk (Expectation) has no keys"),
    (["+seed=3"], "seed=3 is not a config key; the config has algorithm,"),
]


@pytest.mark.parametrize("overrides,expected", UNKNOWN, ids=[u[0][-1] for u in UNKNOWN])
def test_unknown_keys_are_refused_naming_the_full_key_and_the_known_ones(overrides, expected):
    """A misspelled key, also nested, is refused in one line naming its full key, its value and
    the keys that node does have."""
    with pytest.raises(ConfigError) as info:
        validate(_compose(overrides))
    assert str(info.value).startswith(expected) and "\n" not in str(info.value), str(info.value)


BAD_RANGES = [
    ("system=astrobee system.mass=0", "system.mass=0 must be a number in (0, inf)"),
    ("system.margin=1", "system.margin=1 must be a number in (1, inf)"),
    ("system.discs=[[1,2,-0.5]]", "system.discs=[[1, 2, -0.5]] must be a list of discs [c_x, c_y, r] with r > 0"),
    ("system.goal=[1,2,3,4]", "system.goal=[1, 2, 3, 4] must be a list of 1 to 3 numbers"),
    ("system.steps=2.5", "system.steps=2.5 must be a positive integer"),
    ("optimizer=sgd optimizer.momentum=1", "optimizer.momentum=1 must be a number in [0, 1)"),
    ("optimizer.betas=[0.9,1.0]", "optimizer.betas=[0.9, 1.0] must be a list of 2 numbers in [0, 1)"),
    ("optimizer._partial_=false", "optimizer._partial_=false must be true"),
    ("logging.progress=maybe", "logging.progress='maybe' must be true or false"),
    ("algorithm.eta=nan", "algorithm.eta=nan must be a number in [0, 1e+30]"),
    ("scenarios.n_paths=1e3", "scenarios.n_paths=1000.0 must be a positive integer"),
    ("+distributed.timeout_s=0", "distributed.timeout_s=0 must be a number in (0, 1e+06]"),
    ("allow_config_change=1", "allow_config_change=1 must be true or false"),
    ("system._target_=risk_control.systems.Nope", "system._target_='risk_control.systems.Nope' must name an "
                                                  "importable class"),
]


@pytest.mark.parametrize("override,expected", BAD_RANGES, ids=[b[0] for b in BAD_RANGES])
def test_out_of_range_values_name_key_value_and_bound(override, expected):
    """Values of the right type but out of range, in every group, give the exact one-line message."""
    with pytest.raises(ConfigError) as info:
        validate(_compose(override.split()))
    assert str(info.value) == expected


def test_an_interpolated_value_names_its_source():
    """A bad value that comes from an interpolation is reported with the interpolation, so the
    user sees which key to fix (here lr = x0[0] = -1, valid as a position, not as a step)."""
    cfg = _compose(["system.x0=[-1,0,0]"])
    cfg.optimizer.lr = "${system.x0[0]}"
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    assert str(info.value) == "optimizer.lr=-1 must be a number in [0, 1e+30] (it is ${system.x0[0]})"


def test_resume_changes_lists_problem_keys_but_not_free_ones():
    """A resumed config that changes α and η but also the iteration count, the logging and the
    output directory: only α and η are listed, each as (key, old, new)."""
    saved = OmegaConf.to_yaml(_compose(), resolve=True)
    cfg = _compose(["risk.alpha=0.2", "algorithm.eta=0.01", "algorithm.iterations=999", "logging.interval=3",
                    "output_dir=/elsewhere"])
    changes = resume_changes(saved, cfg)
    assert [key for key, _, _ in changes] == ["algorithm.eta", "optimizer.lr", "risk.alpha"]
    assert ("risk.alpha", 0.05, 0.2) in changes
    assert describe_changes(changes[-1:]) == "risk.alpha: 0.05 → 0.2"
    assert resume_changes(saved, _compose(["algorithm.iterations=5"])) == []


def test_a_class_the_schema_does_not_list_gets_its_keys_from_its_signature():
    """A _target_ outside the schema (a user's own class) may take exactly its constructor's
    keyword arguments: a misspelled one is refused naming the ones that exist."""
    from risk_control.config.schema import TRAIN_SCHEMA
    from risk_control.config.check import check

    node = OmegaConf.create({"system": {"_target_": "torch.nn.Linear", "in_features": 2, "out_featurs": 3}})
    with pytest.raises(ConfigError) as info:
        check(node, type(TRAIN_SCHEMA)({"system": TRAIN_SCHEMA.fields["system"]}))
    assert str(info.value) == ("system.out_featurs=3 is not a config key; system (Linear) has bias, device, "
                               "dtype, in_features, out_features; did you mean system.out_features?")


def test_a_resumed_run_writes_into_its_checkpoints_run_directory(tmp_path):
    """${resume_dir:...} (conf/train.yaml's output_dir) gives the resumed checkpoint's run directory
    for a run dir or a file in its checkpoints/, and the default otherwise."""
    from risk_control.config.compose import resume_directory

    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last.pt").write_bytes(b"")
    (tmp_path / "loose.pt").write_bytes(b"")
    assert resume_directory(str(tmp_path / "run"), "new") == str(tmp_path / "run")
    assert resume_directory(str(tmp_path / "run" / "checkpoints" / "last.pt"), "new") == str(tmp_path / "run")
    assert resume_directory(str(tmp_path / "loose.pt"), "new") == "new"  # not inside a run directory
    assert resume_directory(str(tmp_path / "missing"), "new") == "new"   # the trainer's load reports it
    assert resume_directory(None, "new") == "new"
    assert OmegaConf.has_resolver("resume_dir")
