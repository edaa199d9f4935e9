"""The virtual collision check (forsim.rollout.collide): RIFT's inflated boxes of the other agents against bare
boxes, on hand states and against RIFT's formula."""

from __future__ import annotations

import pytest
import torch

from forsim.checks import ConfigError
from forsim.config import compose, validate
from forsim.reward import DenseRewardModel
from forsim.rollout.center import PerfectTracking
from forsim.rollout.collide import CONTACT, BoxInflation
from forsim.rollout.forward import ForwardSimulator
from forsim.rollout.others import ConstantAction

from .test_rollout import DT, T, road_scene, straight_candidates

RIFT = BoxInflation()


def _sim(collision):
    cfg = compose(["model=small"])
    return ForwardSimulator(PerfectTracking(), ConstantAction(), None, None, DenseRewardModel(), cfg.model, dt=DT,
                            horizon_s=T * DT, collision=collision)


def _tailgate(gap: float, lead_lane_y: float = 0.0):
    """The CBV at 20 m/s with a lead at the same speed ``gap`` [m] ahead (bumper to bumper), the AV far behind."""
    agents = [(-80.0, 8.0, 0.0, 20.0, 0.0, 0.0), (0.0, 0.0, 0.0, 20.0, 0.0, 0.0),
              (5.0 + gap, lead_lane_y, 0.0, 20.0, 0.0, 0.0)]
    scene = torch.stack([road_scene(agents)])
    candidate = straight_candidates(0.0, 0.0, [20.0], [0.0])[None]
    return scene, torch.ones(1, dtype=torch.long), candidate, torch.ones(1, 1, dtype=torch.bool)


@pytest.mark.parametrize("collision, flagged", [(RIFT, True), (CONTACT, False)])
def test_a_tailgate_2_5_m_behind_is_flagged_with_inflation_and_not_without(collision, flagged):
    out = _sim(collision)(*_tailgate(2.5))
    assert bool(out["collision"].any()) is flagged
    if flagged:  # from the first frame on: 2.5 m is inside the lead's inflated 2.75 m at each bumper
        assert bool(out["collision"][0, 0, 0])


def test_inflation_leaves_a_safe_gap_and_the_next_lane_alone():
    assert not _sim(RIFT)(*_tailgate(4.0))["collision"].any()  # beyond +2.75 m
    assert not _sim(RIFT)(*_tailgate(2.5, lead_lane_y=4.0))["collision"].any()  # 2.2 m wide at most: 4 m apart


def test_the_factors_are_rifts_formula():
    speed = torch.tensor([20.0, 0.5])
    for frame in (0, 20, 35, 39):
        length, width = RIFT.factors(speed, frame, 40)
        # moving: half length x max(2.0, 1.2 i / T), half width x max(1.0, 1.3 i / T), both x 1.1
        assert length[0] == pytest.approx(1.1 * max(2.0, 1.2 * frame / 40))
        assert width[0] == pytest.approx(1.1 * max(1.0, 1.3 * frame / 40))
        # slower than 1 m/s: slow_speed_extent_factor_ego (1) x 1.1
        assert length[1] == pytest.approx(1.1) and width[1] == pytest.approx(1.1)
    assert RIFT.factors(speed, 39, 40)[1].max() < 1.43 + 1e-6
    boxes = torch.tensor([[1.0, 2.0, 0.3, 5.0, 2.0]])
    grown = RIFT(boxes, torch.tensor([20.0]), 0, 40)
    assert grown[0, :3].tolist() == boxes[0, :3].tolist()  # about its centre
    assert grown[0, 3:].tolist() == pytest.approx([11.0, 2.2])
    assert CONTACT.bare and torch.equal(CONTACT(boxes, torch.tensor([20.0]), 0, 40), boxes)


def test_the_defaults_are_rifts_and_a_bad_value_is_a_config_error():
    cfg = compose([])
    assert cfg.collision.name == "rift"
    assert _sim(None).collision == CONTACT  # built directly, the simulator checks contact
    with pytest.raises(ConfigError) as err:
        validate(compose(["collision.ratio=0", "collision.width_growth=-1", "others.held=sometimes",
                          "reward.lane_terms=nearest"]))
    for problem in ("collision.ratio=0 must be > 0", "collision.width_growth=-1 must be >= 0",
                    "others.held='sometimes': one of rift, acceleration",
                    "reward.lane_terms='nearest': one of reference, closest"):
        assert problem in str(err.value)
    assert cfg.others.held == "rift" and cfg.reward.lane_terms == "reference"  # RIFT's, the defaults
    with pytest.raises(ValueError, match="collision.ratio=0"):
        BoxInflation(ratio=0.0)
