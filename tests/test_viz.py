"""forsim.viz writes its figures (cheap inputs: untrained networks, short horizons)."""

from __future__ import annotations

import pandas as pd
import pytest
import torch
from PIL import Image

from forsim.viz import (
    curve_groups,
    end_spread,
    plot_metric_bars,
    plot_paradigms,
    plot_training_curves,
    save_episode_gif,
)


def png_ok(path) -> None:
    assert path.stat().st_size > 2000
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 200 and im.size[1] > 100


def test_metric_bars_and_training_curves(tmp_path):
    cols = ("BR", "RP", "ORR", "CPK")
    data = {(m, s): v for m in cols for s, v in (("mean", [0.0, 900.0 if m == "RP" else 1.0, float("nan")]),
                                                   ("std", [0.0, 10.0, float("nan")]), ("n", [3, 3, 0]))}
    frame = pd.DataFrame(data, index=["Constant-Action", "Single-Prediction", "Stepwise Prediction"])
    png_ok(plot_metric_bars(frame, cols, tmp_path / "bars.png", title="Table III"))

    scalars = tmp_path / "run" / "finetune" / "scalars"
    (scalars / "predictor").mkdir(parents=True)
    (scalars / "loss_total.csv").write_text("1,0.9\n2,0.7\n3,0.6\n")
    (scalars / "predictor" / "loss.csv").write_text("1,2.0\n2,1.5\n")
    (scalars / "empty.csv").write_text("")
    path = plot_training_curves(tmp_path / "run")
    assert path == tmp_path / "run" / "training_curves.png"
    png_ok(path)


def test_training_curves_are_grouped_by_what_they_tell():
    names = ["loss_objective", "probe/kl_to_il", "closed_loop/collisions", "predictor/loss", "time/collect_s",
             "clip_fraction", "mystery", "loss_critic", "probe/greedy_changed", "fidelity/cbv_ade", "fidelity/recall"]
    groups = dict(curve_groups(names))
    assert groups["objective"] == [("loss_critic", "loss"), ("loss_objective", "loss")]  # by pattern, then name
    assert groups["how far the policy moved"] == [("probe/kl_to_il", "nats"), ("probe/greedy_changed", "fraction"),
                                                  ("clip_fraction", "fraction")]
    assert groups["closed-loop outcomes"] == [("closed_loop/collisions", "count")]
    assert groups["the virtual world's fidelity"] == [("fidelity/recall", "fraction"), ("fidelity/cbv_ade", "m")]
    assert groups["the predictor"] == [("predictor/loss", "loss")]
    assert groups["data and time"] == [("time/collect_s", "s")]
    assert groups["other"] == [("mystery", "")]
    assert list(groups) == ["objective", "how far the policy moved", "closed-loop outcomes",
                            "the virtual world's fidelity", "the predictor", "data and time", "other"]


def test_end_spread():
    states = torch.zeros(1, 3, 4, 8)
    states[0, 1, -1, 0] = 10.0
    states[0, 2, -1, 0] = 50.0
    assert float(end_spread(states, torch.tensor([[True, True, False]]))) == pytest.approx(10.0)
    assert float(end_spread(states, torch.tensor([[True, False, False]]))) == 0.0


@pytest.fixture(scope="module")
def world_state(tiny_cfg):
    from forsim.envs.world import World

    world = World(tiny_cfg.env, seed=0)
    for _ in range(10):
        world.step_frame()
    return world.scene()


@pytest.mark.slow
def test_plot_paradigms_on_a_real_state(tiny_cfg, world_state, tmp_path, one_thread):
    from forsim.models.planner import Planner
    from forsim.models.predictor import Predictor

    torch.manual_seed(0)
    planner = Planner.from_cfg(tiny_cfg.model).eval()
    predictor = Predictor.from_cfg(tiny_cfg.model).eval()
    center = 1  # the vehicle nearest to the AV
    path = plot_paradigms(world_state, center, planner, predictor, tiny_cfg, path=tmp_path / "paradigms.png")
    png_ok(path)


def test_episode_gif(tiny_cfg, tmp_path, one_thread):
    from forsim.models.planner import Planner

    torch.manual_seed(0)
    path = save_episode_gif(tiny_cfg, Planner.from_cfg(tiny_cfg.model), tmp_path / "episode.gif", seed=500_000,
                            duration=1.0)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 11  # the reset frame and ten 0.1 s frames
        assert im.size == (900, 220)


@pytest.mark.slow
def test_paradigms_command_picks_a_driving_log_state(tiny_cfg, tiny_logs, tiny_pretrained, tmp_path, one_thread):
    from forsim.viz import paradigms_command, pick_states

    states, agents = pick_states(tiny_logs, tiny_cfg, tiny_pretrained.planner, pool=4)
    assert 0 < len(states) <= 4
    assert (tiny_logs["scene"].role[states, agents] == 2).all()  # background vehicles
    png_ok(paradigms_command(tiny_cfg, tmp_path / "p.png", pool=3))


def test_gif_of_a_missing_run_folder_says_so(tmp_path, capsys):
    from forsim.viz import main

    with pytest.raises(SystemExit) as exit_:
        main(["gif", "--run", str(tmp_path / "no_such_run")])
    assert exit_.value.code == 2
    assert f"--run {tmp_path / 'no_such_run'}: no such folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["gif", "--run", str(tmp_path)])
    assert "not a forsim run folder" in capsys.readouterr().err


def test_gif_goes_into_the_run_folder_by_default(tmp_path, monkeypatch):
    import forsim.viz

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text("- budget=tiny\n")
    written = []
    monkeypatch.setattr(forsim.viz, "_planner_of_run", lambda cfg, run: None)
    monkeypatch.setattr(forsim.viz, "save_episode_gif", lambda cfg, planner, path, *args: written.append(path) or path)
    assert forsim.viz.main(["gif", "--run", str(run), "--seed", "500000"]) == 0
    assert written == [run / "episode.gif"]
