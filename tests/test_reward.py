"""Reward terms, returns and group advantages against hand computations."""

import math

import pytest
import torch

from forsim.reward import (
    DenseRewardModel,
    RewardModel,
    SparseRewardModel,
    dense_terms,
    discounted_return,
    group_advantage,
    kinematics_from_states,
    sparse_terms,
)
from forsim.scene import AgentFeature as AF

t = torch.tensor


def terms(**kw):
    base = dict(speed=t(10.0), acc=t(0.0), yaw_acc=t(0.0), d=t(0.0), theta=t(0.0), v_max=t(30.0),
                collision=t(False), offroad=t(False))
    base.update(kw)
    return dense_terms(**base)


def test_dense_terms_on_a_clean_lane_following_step():
    r = terms()
    assert r["collision"] == 0 and r["offroad"] == 0 and r["comfort"] == 0
    assert r["lane_alignment"] == pytest.approx(0.5 * 0.25)
    # centring at d = 0: -0.6 * (0 - 0.05 / exp(-0.5))
    assert r["centering"] == pytest.approx(-0.6 * (-0.05 / math.exp(-0.5)))
    assert r["velocity"] == pytest.approx(0.1 * 10.0)
    assert r["time"] == pytest.approx(-0.1)


def test_dense_collision_offroad_and_comfort():
    r = terms(collision=t(True), offroad=t(True), acc=t(-4.5), yaw_acc=t(5.0), speed=t(12.0))
    assert r["collision"] == pytest.approx(-(20 + 12))
    assert r["offroad"] == pytest.approx(-5.0)
    assert r["comfort"] == pytest.approx(-0.8 * 2)
    assert terms(acc=t(3.9))["comfort"] == 0


def test_dense_heading_and_offset_terms():
    theta, d, v = 2.0, 1.2, 8.0  # driving backwards-ish, off-centre
    r = terms(theta=t(theta), d=t(d), speed=t(v))
    cos = math.cos(theta)
    assert r["lane_alignment"] == pytest.approx(0.5 * (cos + 0.05 * v * cos + 0.25 * (1 - theta / (math.pi / 2))))
    assert r["centering"] == 0  # cos theta <= 0.5: no centring term
    assert r["velocity"] == 0  # max(cos, 0) = 0
    r = terms(theta=t(0.3), d=t(-d), speed=t(v))
    assert r["centering"] == pytest.approx(-0.6 * (d - 0.05 / math.exp(d - 0.5)))
    assert r["velocity"] == pytest.approx(0.1 * math.cos(0.3) * v)


def test_velocity_term_bounds_use_lane_speed_limit():
    assert terms(speed=t(2.9))["velocity"] == 0
    assert terms(speed=t(31.0), v_max=t(30.0))["velocity"] == 0
    assert terms(speed=t(29.0), v_max=t(30.0))["velocity"] == pytest.approx(2.9)
    assert terms(speed=t(0.0), acc=t(0.0))["time"] == 0


def test_sparse_terms():
    r = sparse_terms(t([True, False, True]), t([False, True, True]))
    assert torch.equal(sum(r.values()), t([-15.0, -15.0, -30.0]))


def test_return_is_discounted_and_stops_after_first_collision():
    reward = t([[1.0, 1.0, 1.0, 1.0], [1.0, -30.0, 5.0, 5.0]])
    collision = t([[False] * 4, [False, True, False, True]])
    g = 0.9
    out = discounted_return(reward, collision, g)
    assert out[0] == pytest.approx(1 + g + g**2 + g**3)
    assert out[1] == pytest.approx(1 - 30 * g)


def test_group_advantage_zero_mean_unit_std_over_valid_candidates():
    torch.manual_seed(0)
    r = torch.randn(5, 12) * 7 + 3
    valid = torch.rand(5, 12) > 0.3
    valid[:, :2] = True
    a = group_advantage(r, valid)
    for b in range(5):
        av = a[b][valid[b]]
        assert av.mean().abs() < 1e-5
        assert av.std(correction=0) == pytest.approx(1.0, abs=1e-4)  # the population std, RIFT's np.std
        assert torch.all(a[b][~valid[b]] == 0)
    hand = (r[0][valid[0]] - r[0][valid[0]].mean()) / (r[0][valid[0]].std(correction=0) + 1e-5)
    assert torch.allclose(a[0][valid[0]], hand)


def test_group_advantage_of_single_or_equal_candidates_is_zero():
    a = group_advantage(t([[3.0, 1.0, 2.0], [2.0, 2.0, 2.0]]), t([[True, False, False], [True] * 3]))
    assert torch.all(a == 0)


def test_kinematics_from_states():
    states = torch.zeros(4, len(AF))
    states[:, AF.SPEED] = t([10.0, 11.0, 11.5, 11.5])
    states[:, AF.YAW] = t([0.0, 0.01, 0.03, 0.06])
    speed, acc, yaw_acc = kinematics_from_states(states, 0.1)
    assert torch.allclose(acc, t([10.0, 5.0, 0.0]))
    assert torch.allclose(yaw_acc, t([0.0, 1.0, 1.0]), atol=1e-4)
    assert torch.equal(speed, states[1:, AF.SPEED])


def test_reward_model_from_config_values():
    dense = DenseRewardModel("dense", gamma=0.98, collision=-20.0, time=-0.2)
    r = dense.step_reward(t(0.0), t(1.0), t(0.0), t(0.0), t(0.0), t(30.0), t(False), t(False))
    assert r == pytest.approx(0.5 * 0.25 + 0.6 * 0.05 / math.exp(-0.5) - 0.2)
    sparse = SparseRewardModel("sparse", collision=-15.0, offroad=-15.0)
    assert sparse.step_reward(None, None, None, None, None, None, t(True), t(False)) == -15.0
    with pytest.raises(TypeError, match="abstract"):
        RewardModel("shaped")  # a reward model is a subclass, picked by the config's _target_


def test_the_reward_is_chosen_by_target_and_checks_its_arguments():
    from hydra.utils import instantiate

    from forsim.checks import ConfigError
    from forsim.config import compose

    for choice, cls in (("dense", DenseRewardModel), ("sparse", SparseRewardModel)):
        cfg = compose([f"reward={choice}"]).reward
        model = instantiate(cfg)
        assert type(model) is cls and model.name == choice and cfg._target_ == f"forsim.reward.{cls.__name__}"
    custom = instantiate({"_target_": "forsim.reward.SparseRewardModel", "name": "dense", "collision": -1.0})
    assert isinstance(custom, SparseRewardModel)  # the target picks the model, not the name
    assert custom.step_reward(None, None, None, None, None, None, t(True), t(True)) == -16.0
    with pytest.raises(ConfigError, match=r"reward\.gamma=1\.5 must be in \(0, 1\]"):
        DenseRewardModel(gamma=1.5)
    with pytest.raises(ConfigError, match="reward.comfort: SparseRewardModel .* has no such weight"):
        SparseRewardModel("sparse", comfort=-0.8)


def test_a_fixed_velocity_bound_replaces_the_lane_speed_limit():
    """reward.v_max=20 (RIFT's CARLA bound): at 25 m/s on a 30 m/s lane the velocity term pays nothing; with the
    default (null: the lane's limit) it pays 0.1 x 25."""
    from forsim.reward import DenseRewardModel

    args = [torch.tensor([25.0]), torch.zeros(1), torch.zeros(1), torch.zeros(1), torch.zeros(1),
            torch.tensor([30.0]), torch.zeros(1, dtype=torch.bool), torch.zeros(1, dtype=torch.bool)]
    assert float(DenseRewardModel().terms(*args)["velocity"]) == pytest.approx(2.5)
    assert float(DenseRewardModel(v_max=20.0).terms(*args)["velocity"]) == 0.0
    assert float(DenseRewardModel(v_max=20.0).terms(*[torch.tensor([15.0]), *args[1:]])["velocity"]) == \
        pytest.approx(1.5)


def test_the_velocity_bound_rows_run_in_the_ablation_sweep():
    from forsim.config import compose
    from forsim.rows import presets_of, row_of, run_identity

    assert {"rift_vmax20", "forsim_vmax20"} <= set(presets_of("I", ablation=True))
    for preset, table_key in (("rift_vmax20", "rift_vmax20"), ("rift", "rift")):
        cfg = compose([f"experiment={preset}"])
        assert row_of("I", run_identity(cfg)).key == table_key  # the bound tells the rows apart
