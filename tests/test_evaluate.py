"""forsim.evaluate on a real tiny evaluation: the reward column, R and episode_metrics.csv."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from forsim.demos import episode_seeds
from forsim.evallog import EVAL_LOG, LEGACY_EVAL_LOG, read_eval_log, write_eval_log, write_eval_log_csv
from forsim.evaluate import evaluate_stage
from forsim.metrics import REGISTRY, compute_metrics, episode_columns

from .conftest import compose_cfg


def _short(cfg, episodes: int, duration: float):
    return OmegaConf.merge(cfg, {"budget": {"eval": {"episodes": episodes, "duration": duration}}})


@pytest.mark.slow
def test_evaluation_writes_rewards_r_and_episode_metrics(tiny_cfg, tiny_pretrained, tmp_path, one_thread):
    cfg = _short(tiny_cfg, 2, 4.0)
    evaluate_stage(cfg, tiny_pretrained.planner, tmp_path)
    log = read_eval_log(tmp_path)
    metrics = pd.read_csv(tmp_path / "metrics.csv").iloc[0]
    per_episode = pd.read_csv(tmp_path / "episode_metrics.csv")

    # One reward per CBV slot and decision step, on that vehicle's row at the step's last tick.
    rewarded = log[log.reward.notna()]
    assert len(rewarded) > 0 and (rewarded.tick % 5 == 0).all()
    assert not rewarded.duplicated(["episode", "tick", "agent_id"]).any()
    assert set(rewarded.role) <= {"cbv", "background"}
    assert metrics.R == pytest.approx(rewarded.reward.mean(), rel=1e-6)

    # One row per evaluation episode, its seed, and parts that pool to metrics.csv's values.
    # and its scenario (the env's, outside env=mix), as in every tick of the log.
    assert tuple(c for c in per_episode.columns if c != "scenario") == episode_columns()
    assert list(per_episode.columns[:3]) == ["episode", "seed", "scenario"]
    assert set(per_episode.scenario) == set(log.scenario) == {"highway"}
    assert per_episode.episode.tolist() == [0, 1]
    assert per_episode.seed.tolist() == episode_seeds("eval", int(cfg.seed), 2)
    assert per_episode["R.cbv_steps"].sum() == len(rewarded)
    for m in (m for m in REGISTRY if m.parts is not None):
        num, den, scale = (per_episode[c] for c in m.part_columns)
        pooled = scale[0] * num.sum() / den.sum() if den.sum() > 0 else math.nan
        if math.isnan(metrics[m.key]):
            assert math.isnan(pooled), m.key
        else:
            # metrics.csv comes from the in-memory log, the parts through a CSV: equal to float32 rounding.
            assert pooled == pytest.approx(metrics[m.key], rel=1e-6, abs=1e-9), m.key


@pytest.mark.slow
def test_evaluation_scores_the_runs_reward_model(tiny_pretrained, cache_dir, tmp_path, one_thread):
    # reward=sparse: -15 per frame in collision and per frame off the road, nothing else, so every
    # logged step reward is a multiple of -15 (the dense model's would not be).
    cfg = _short(compose_cfg("budget=tiny", "reward=sparse", f"cache_dir={cache_dir}"), 1, 3.0)
    evaluate_stage(cfg, tiny_pretrained.planner, tmp_path)
    rewards = read_eval_log(tmp_path).reward.dropna().to_numpy()
    assert len(rewards) > 0
    np.testing.assert_allclose(np.remainder(rewards, 15.0), 0.0, atol=1e-4)
    assert (rewards <= 0).all()


@pytest.mark.slow
def test_evaluation_in_worker_processes_logs_what_one_process_does(cache_dir, tiny_pretrained):
    # Each episode depends on its seed alone: two processes (highway-env's worlds; the torch world plays them side by
    # side in one) give the same log, in episode order.
    from forsim.evaluate import play_evaluation

    cfg = _short(compose_cfg("budget=tiny", "world=highway_env", f"cache_dir={cache_dir}"), 3, 2.0)
    seeds = episode_seeds("eval", int(cfg.seed), 3)
    one = play_evaluation(cfg, tiny_pretrained.planner.eval(), seeds, workers=1)
    two = play_evaluation(cfg, tiny_pretrained.planner.eval(), seeds, workers=2)
    assert one.episode.unique().tolist() == [0, 1, 2]
    pd.testing.assert_frame_equal(one, two)


@pytest.mark.slow
def test_the_parquet_log_reads_back_as_written_and_an_old_runs_csv_log_alike(tiny_cfg, tiny_pretrained, tmp_path,
                                                                             one_thread):
    from forsim.evaluate import play_evaluation

    cfg = _short(tiny_cfg, 2, 3.0)
    frame = play_evaluation(cfg, tiny_pretrained.planner.eval(), episode_seeds("eval", int(cfg.seed), 2))
    assert frame.reward.isna().any() and frame.reward.notna().any()  # NaN on every row but the rewarded ones
    assert (frame.dtypes[["x", "speed", "acc"]] == np.float32).all()
    new, old, both = tmp_path / "new", tmp_path / "old", tmp_path / "both"
    write_eval_log(new / EVAL_LOG, frame)
    write_eval_log_csv(old / LEGACY_EVAL_LOG, frame)  # what a run made before the Parquet log wrote
    read = read_eval_log(new)
    pd.testing.assert_frame_equal(read, frame, check_exact=True)  # dtypes and values, NaNs included
    pd.testing.assert_frame_equal(read_eval_log(old), read, check_exact=True)
    assert pd.Series(compute_metrics(read, cfg.metrics)).equals(pd.Series(compute_metrics(frame, cfg.metrics)))

    # Both present: the Parquet file is the log; neither: an error naming both.
    write_eval_log(both / EVAL_LOG, frame)
    write_eval_log_csv(both / LEGACY_EVAL_LOG, frame.iloc[:10])
    assert len(read_eval_log(both)) == len(frame)
    with pytest.raises(FileNotFoundError, match=f"{EVAL_LOG}, or {LEGACY_EVAL_LOG}"):
        read_eval_log(tmp_path)
