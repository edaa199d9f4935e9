"""Imitation pre-training: samples and targets, loss goes down, cache reuse, checkpoint mismatch."""

from __future__ import annotations

import pytest
import torch

from forsim import pretrain
from forsim.cache import CorruptCacheError
from forsim.models.planner import Planner
from forsim.models.predictor import Predictor
from forsim.scene import ROLE_PAD

from .conftest import compose_cfg


def test_samples_are_vehicles_with_a_whole_future(tiny_logs, tiny_cfg):
    pairs = pretrain.make_samples(tiny_logs, tiny_cfg.model.horizon)
    s, a = pairs[:, 0], pairs[:, 1]
    assert len(pairs) > 0
    assert tiny_logs["future_valid"][s, a].all()
    assert (tiny_logs["scene"].role[s, a] != ROLE_PAD).all()


def test_targets_are_the_logged_future_in_the_agent_frame(tiny_logs, tiny_cfg):
    pairs = pretrain.make_samples(tiny_logs, tiny_cfg.model.horizon)[:32]
    b = pretrain.batch(tiny_logs, pairs, tiny_cfg.model)
    # An IDM vehicle's next logged point is ahead of it, about speed * dt away, near its own heading.
    speed = tiny_logs["scene"].agents[pairs[:, 0], pairs[:, 1], -1, 3]
    first = b["target"][:, 0]
    assert torch.allclose(first[:, 0], speed * 0.1, atol=0.2)
    assert first[:, 1].abs().max() < 0.5  # lane changes move sideways at up to a few m/s
    assert b["neighbor_target"].shape[1] == tiny_cfg.model.n_neighbors


def test_target_mode_picks_the_lane_driven_and_the_closest_speed():
    T, R, Nl = 40, 3, 4
    t = torch.arange(1, T + 1) * 0.1
    # Reference lines at lateral offsets 0, +4 (left), -4 (right); the vehicle drifts to +4 at 20 m/s.
    xs = torch.arange(0, 200.0, 5.0)
    refs = torch.stack([torch.stack([xs, torch.full_like(xs, off)], -1) for off in (0.0, 4.0, -4.0)])[None]
    y = (4.0 * torch.clamp(t / 2.0, max=1.0))
    target = torch.zeros(1, T, 6)
    target[0, :, 0], target[0, :, 1] = 20 * t, y
    traj = torch.zeros(1, R, Nl, T, 6)
    for lon, v in enumerate((5.0, 10.0, 19.0, 30.0)):
        traj[0, :, lon, :, 0] = v * t
    ref, lon = pretrain.target_mode(target, refs, torch.ones(1, R, len(xs), dtype=torch.bool),
                                    torch.ones(1, R, dtype=torch.bool), traj)
    assert ref.item() == 1 and lon.item() == 2
    # The left line missing: the vehicle's best remaining line is the current one.
    ref, _ = pretrain.target_mode(target, refs, torch.ones(1, R, len(xs), dtype=torch.bool),
                                  torch.tensor([[True, False, True]]), traj)
    assert ref.item() == 0


@pytest.mark.slow
def test_pretraining_reduces_the_held_out_loss(tiny_cfg, tiny_logs, tiny_pretrained):
    # The untrained planner already proposes its anchor trajectories exactly (its heads start at zero),
    # so the tiny budget's two epochs barely move it: train a little longer on the same tiny logs.
    cfg = compose_cfg("budget=tiny", f"cache_dir={tiny_cfg.cache_dir}", "budget.pretrain.epochs=15",
                      "budget.pretrain.patience=15", "budget.pretrain.predictor_epochs=15")
    torch.manual_seed(cfg.seed)
    fresh_planner = Planner.from_cfg(cfg.model)
    fresh_predictor = Predictor.from_cfg(cfg.model)
    samples = pretrain.make_samples(tiny_logs, cfg.model.horizon)
    _, val = pretrain.split_by_episode(samples, tiny_logs["episode"], cfg.budget.pretrain.val_fraction, cfg.seed)
    before = pretrain.validation_loss(fresh_planner, None, tiny_logs, val, cfg.model, 0.1)
    fresh = pretrain.evaluate_heldout(fresh_planner, fresh_predictor, tiny_logs, val, cfg.model, 0.1)
    # the untrained predictor on the samples train() holds out (those near the AV: budget.pretrain.radius)
    near = pretrain.make_samples(tiny_logs, cfg.model.horizon, cfg.budget.pretrain.radius)
    _, held = pretrain.split_by_episode(near, tiny_logs["episode"], cfg.budget.pretrain.val_fraction, cfg.seed)
    untrained = pretrain.predictor_losses(fresh_predictor.eval(), pretrain.batches(tiny_logs, held, cfg.model),
                                          0.1)["loss"].item()
    trained = pretrain.train(cfg, tiny_logs, progress=False)
    assert trained.metrics["val_loss"] < 0.95 * before
    # the predictor, trained after the planner on its own, keeps its best epoch: never worse than untrained
    assert trained.metrics["predictor_val_loss"] <= untrained + 1e-5
    assert 1 <= trained.metrics["predictor_epochs"] <= cfg.budget.pretrain.predictor_epochs
    # Its candidates come closer to the held-out futures than the untrained anchors, and than constant velocity.
    assert trained.metrics["min_ade"] < min(0.8 * fresh["min_ade"], trained.metrics["cv_ade"])
    for key in ("min_ade", "top_ade", "cv_ade", "pred_ade", "pred_cv_ade"):
        assert tiny_pretrained.metrics[key] > 0


@pytest.mark.slow
def test_the_predictor_learns_what_it_is_shown(tiny_cfg, tiny_logs):
    """fit_predictor with its own optimiser and clip: on the samples it trains on, its loss falls well below the
    untrained predictor's (constant velocity plus a zero residual)."""
    cfg = tiny_cfg
    torch.manual_seed(0)
    predictor = Predictor.from_cfg(cfg.model)
    samples = pretrain.make_samples(tiny_logs, cfg.model.horizon, cfg.budget.pretrain.radius)
    data = pretrain.batches(tiny_logs, samples, cfg.model)
    untrained = pretrain.predictor_losses(predictor.eval(), data, 0.1)["loss"].item()
    fitted, ran, best = pretrain.fit_predictor(predictor, data, data, 0.1, cfg.budget.pretrain, 0, epochs=120,
                                               patience=120, progress=False)
    assert ran == 120 and best < 0.85 * untrained
    assert pretrain.predictor_losses(fitted, data, 0.1)["loss"].item() == pytest.approx(best, rel=1e-4)


def test_held_out_split_is_by_episode(tiny_logs, tiny_cfg):
    samples = pretrain.make_samples(tiny_logs, tiny_cfg.model.horizon)
    train, val = pretrain.split_by_episode(samples, tiny_logs["episode"], 0.5, 0)
    ep = tiny_logs["episode"]
    assert set(ep[train[:, 0]].tolist()).isdisjoint(ep[val[:, 0]].tolist())


def test_cache_is_reused_not_retrained(tiny_cfg, tiny_pretrained, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("pre-training ran again")

    monkeypatch.setattr(pretrain, "train", boom)
    again = pretrain.load_or_pretrain(tiny_cfg, progress=False)
    for a, b in zip(again.planner.state_dict().values(), tiny_pretrained.planner.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_checkpoint_for_another_model_fails_naming_the_keys(tiny_cfg, tiny_pretrained):
    path = pretrain.pretrain_path(tiny_cfg)
    other = compose_cfg("budget=tiny", "model=paper").model
    with pytest.raises(pretrain.CheckpointMismatchError, match=r"model\.d_model: checkpoint 64 vs config 128"):
        pretrain.load_checkpoint(path, other)


def test_missing_or_corrupt_checkpoint_fails_clearly(tmp_path, tiny_cfg):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        pretrain.load_checkpoint(tmp_path / "nope.pt", tiny_cfg.model)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CorruptCacheError, match="not a readable checkpoint"):
        pretrain.load_checkpoint(bad, tiny_cfg.model)


@pytest.mark.slow
def test_rebuilding_a_corrupt_cache_entry_starts_its_logs_afresh(tmp_path, tiny_cfg, tiny_logs):
    cfg = compose_cfg("budget=tiny", f"cache_dir={tmp_path}", "budget.pretrain.epochs=1")
    pretrain.load_or_pretrain(cfg, tiny_logs, progress=False)
    path = pretrain.pretrain_path(cfg)
    logs = sorted(path.with_suffix("").rglob("*.csv"))
    assert logs
    before = {p: p.read_text().count("\n") for p in logs}
    path.write_bytes(b"truncated")  # a corrupt entry: moved aside and rebuilt
    pretrain.load_or_pretrain(cfg, tiny_logs, progress=False)
    assert (path.parent / f"{path.name}.corrupt").exists()
    assert {p: p.read_text().count("\n") for p in logs} == before  # the same rows, not appended twice


def test_a_diverged_pretraining_fails_naming_the_problem(tiny_cfg, tiny_logs, monkeypatch):
    # A held-out loss that is never finite (NaN from the first epoch) leaves no state to keep.
    monkeypatch.setattr(pretrain, "validation_loss", lambda *args, **kwargs: float("nan"))
    with pytest.raises(RuntimeError, match="pre-training diverged.*budget.pretrain.lr"):
        pretrain.train(tiny_cfg, tiny_logs, progress=False)
