"""Output that says what it measured (issue 32, 4): the progress bar counts against the budget
with the stopping rule's status; the figures draw what their legends and labels say; the
exported program's input dtype and the npz keys are documented."""
from __future__ import annotations

import math

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from matplotlib.colors import to_hex

from risk_control.algorithms.schedule import Tracker
from risk_control.io import export as export_module
from risk_control.config.compose import CONF_DIR
from risk_control.figures.costs import cost_density_figure
from risk_control.figures.policy import gain_figure, policy_figure
from risk_control.figures.paths import trajectories_figure
from risk_control.training.loop import train
from risk_control.training.safeguard import stopping_status
from risk_control.policy import Policy
from risk_control.systems import Unicycle

F64 = torch.float64


def test_the_stopping_status_says_where_the_rule_stands():
    tracker = Tracker(window=4, rtol=1e-3)
    assert stopping_status(Tracker(window=0)) == "stop: budget only (window 0)"
    tracker.trace = [3.0, 2.0]
    assert stopping_status(tracker) == "stop: window 2/4 it"
    tracker.trace = [3.0, 1.1, 1.05, 1.0, 1.0, 1.0]
    # the last 5: (1.1 - 1.0) / 1.0; the best before them, 1.1, fell to 1.0
    assert stopping_status(tracker) == "stop: Δρ 10%, best −10% over 4 it (stops < 0.1%)"
    last = Tracker(window=4, rtol=1e-3, selection="last")   # no second criterion: no best shown
    last.trace = list(tracker.trace)
    assert stopping_status(last) == "stop: Δρ 10% over 4 it (stops < 0.1%)"
    tracker.trace.append(math.nan)
    assert "not finite" in stopping_status(tracker)


def test_the_progress_bar_shows_the_budget_as_a_bound(tmp_path, capsys):
    overrides = ["system.steps=20", "scenarios.n_paths=32", "algorithm.iterations=3", "logging.progress=true",
                 "logging.figure_every=null", "logging.checkpoint_every=0", "logging.n_trajectories=0",
                 "reference.iterations=20", "scenarios.device=cpu", f"output_dir={tmp_path}"]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    train(cfg)
    bar = capsys.readouterr().err.replace("\r", "\n").splitlines()
    last = [line for line in bar if line.startswith("GDA:")][-1]
    assert last.startswith("GDA: 3 it (≤ 3) [") and "stop: window 3/50 it" in last, last
    assert "/3 [" not in last and "<" not in last.split("]")[0]  # no n/total, no ETA


def _unicycle():
    system = Unicycle(steps=20, noise_scale=(0.1, 0.1, 0.2), discs=((5.0, 0.6, 0.5), (7.5, -0.7, 0.5))).to(F64)
    reference = torch.zeros(21, 3, dtype=F64)
    reference[:, 0] = torch.linspace(0, 10, 21, dtype=F64)
    return system, Policy(torch.zeros(20, 1, dtype=F64), reference, system.horizon,
                          torch.tensor([[0.0, -0.5, -1.0]], dtype=F64))


def test_a_tail_that_collides_throughout_has_no_orange_legend_entry():
    """The tail's paths that collide are drawn red: when all of them do, the legend names the
    tail in the red entry and shows no orange line that the axes lack."""
    system, policy = _unicycle()
    through = torch.zeros(21, 4, 3, dtype=F64)
    through[:, :, 0] = torch.linspace(0, 10, 21, dtype=F64)[:, None]
    through[:, :, 1] = 0.6  # along y = 0.6: straight through the first disc
    fig = trajectories_figure(system, through, policy.reference, tail=through, tail_label="the 4 costliest")
    legend = fig.legends[0]
    colours = [to_hex(h.get_color()) for h in legend.legend_handles if hasattr(h, "get_linestyle")
               and h.get_linestyle() == "-" and h.get_marker() in ("None", "", None)]
    assert to_hex("tab:orange") not in colours
    assert any("all of the 4 costliest" in t.get_text() for t in legend.get_texts())
    clear = through.clone()
    clear[:, :, 1] = 0.0
    clear[:, :2, 1] = 0.6  # two of four collide
    labels = [t.get_text() for t in trajectories_figure(system, clear, tail=clear, tail_label="tail").legends[0]
              .get_texts()]
    assert "tail; 2 of them collide (red)" in labels


def test_the_cost_density_shows_the_tail_the_tail_figure_shows():
    """On a log density axis whose floor is one path's bump, a single costly path in 10⁴ shows."""
    costs = np.concatenate([np.random.default_rng(0).lognormal(0.0, 0.1, 9999), [50.0]])
    fig = cost_density_figure({"a": costs})
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and "log scale" in ax.get_ylabel()
    x, y = ax.lines[0].get_data()
    bump = y[np.argmin(np.abs(x - 50.0))]
    assert bump > ax.get_ylim()[0]  # above the floor: visible


def test_a_constant_gain_is_drawn_as_its_entries_and_the_feedforward_label_names_its_control():
    system, policy = _unicycle()
    other = Policy(policy.feedforward, policy.reference, system.horizon, 2 * policy.gain)
    fig = gain_figure({"p": policy, "q": other}, system.horizon, control_names=system.control_names,
                      state_names=system.state_names)
    ax = fig.axes[0]
    assert not ax.lines or all(np.size(line.get_ydata()) <= 2 for line in ax.lines)  # no flat lines along t
    heights = sorted(round(p.get_height(), 6) for p in ax.patches)
    assert heights == sorted([0.0, -0.5, -1.0, 0.0, -1.0, -2.0])
    assert [t.get_text() for t in ax.get_xticklabels()] == list(system.state_names)
    fig = policy_figure({"p": policy}, system.horizon, control_names=system.control_names,
                        state_names=system.state_names)
    assert fig.axes[0].get_ylabel() == "feedforward of ω"


def test_the_export_documents_its_input_dtype_and_the_npz_keys():
    doc = export_module.__doc__
    for key in ("``system``", "``formula``", "``feedforward``", "``times``", "``horizon``"):
        assert key in doc, key
    assert "float32 or float64" in doc and "returns u in their dtype" in doc


def test_policy_pt2_takes_float64_as_well_as_the_runs_float32(tmp_path):
    """numpy's float64, uncast: the exported program returns u in the inputs' dtype, the float32
    policy's numbers evaluated in it, for each kind of feedback (a gain, gains along t, a module)."""
    from risk_control.io.export import export_policy
    from risk_control.feedback import MLPFeedback, TimeVaryingFeedback

    g = torch.Generator().manual_seed(0)
    n, m, steps, horizon = 3, 2, 12, 6.0
    feedforward, reference = torch.randn(steps, m, generator=g), torch.randn(steps + 1, n, generator=g)
    tv = TimeVaryingFeedback(n, m, horizon, segments=3, dtype=torch.float32)
    with torch.no_grad():
        for p in tv.parameters():
            p.copy_(torch.randn(p.shape, generator=g))
    kinds = {"gain": Policy(feedforward, reference, horizon, torch.randn(m, n, generator=g)),
             "gains": Policy(feedforward, reference, horizon, feedback=tv),
             "module": Policy(feedforward, reference, horizon,
                              feedback=MLPFeedback(n, m, horizon, dtype=torch.float32))}
    t = torch.linspace(-1.0, 7.0, 33)
    x = reference[torch.clamp((t / 0.5 + 1e-6).floor().long(), 0, steps - 1)] + torch.randn(33, n, generator=g)
    for kind, policy in kinds.items():
        export_policy(policy, tmp_path / kind, ["pt2"])
        program = torch.export.load(str(tmp_path / kind / "policy.pt2")).module()
        narrow, wide = program(t, x), program(t.double(), x.double())
        assert narrow.dtype == torch.float32 and wide.dtype == torch.float64, kind
        torch.testing.assert_close(wide.float(), narrow, rtol=1e-5, atol=1e-5)
