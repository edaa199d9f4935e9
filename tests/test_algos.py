"""Fine-tuning losses against hand computations, trainable-parameter isolation, and the IDM + MOBIL teacher
in hand-built scenes (and against highway-env's own IDM / MOBIL)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from forsim.algos import (
    GRPOLoss,
    Need,
    PPOLoss,
    REINFORCELoss,
    RIFTLoss,
    RSLoss,
    RTRLoss,
    SFTLoss,
    Teacher,
    ValueNet,
    loss_needs,
    make_loss,
    make_teacher,
    select_action,
    teacher_candidate,
    teacher_reward,
    uses_forward_simulation,
)
from forsim.algos.common import categorical_kl, masked_log_softmax
from forsim.algos.rs import shaped_reward
from forsim.algos.teacher import idm_acceleration
from forsim.models.planner import Planner
from forsim.scene import MAX_BRANCHES, ROLE_AV, ROLE_BACKGROUND, ROLE_CBV, ROLE_PAD, Scene

from .conftest import compose_cfg, fine_tuning_algos

D = 16


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def planner() -> Planner:
    return Planner(d_model=D, n_heads=2, encoder_layers=1, decoder_layers=1, n_ref=3, n_lon=2, horizon=10)


def uniform(p: Planner) -> Planner:
    """Zero the ScoreHead's last layer: every valid candidate gets the same logit, so the new policy is
    uniform over the valid candidates whatever the query (its gradient still flows to that layer)."""
    with torch.no_grad():
        p.score_head.net[-1].weight.zero_()
        p.score_head.net[-1].bias.fill_(0.3)
    return p


def log(x):
    return torch.tensor(x).log()


def group_batch(old_p, adv, valid=None, ref_p=None):
    old_p = torch.tensor(old_p)
    b, G = old_p.shape
    valid = torch.ones(b, G, dtype=torch.bool) if valid is None else torch.tensor(valid)
    td = TensorDict(query=torch.randn(b, G, D), valid=valid, old_logits=old_p.clamp_min(1e-12).log(),
                    group_advantage=torch.tensor(adv), action=torch.zeros(b, dtype=torch.long), batch_size=[b])
    if ref_p is not None:
        td["ref_logits"] = torch.tensor(ref_p).clamp_min(1e-12).log()
    return td


def grads(module) -> list[torch.Tensor]:
    return [p.grad if p.grad is not None else torch.zeros_like(p) for p in module.parameters()]


# ---------------------------------------------------------------------------------------------- RIFT / GRPO


def test_rift_dual_clip_gives_c_times_advantage_for_a_large_ratio():
    p = uniform(planner())
    loss = RIFTLoss(p)  # eps 0.2, c 3
    # New policy 0.5 / 0.5; old 0.1 / 0.9 -> rho = 5, 0.5556.
    out = loss(group_batch([[0.1, 0.9]], [[-1.0, 0.0]]))
    # psi_0 = max(min(5 * -1, 1.2 * -1), 3 * -1) = -3 = c A; psi_1 = 0; loss = -(1/2)(-3 + 0).
    assert out["loss_objective"].item() == pytest.approx(1.5, rel=1e-5)
    assert out["dual_clip_fraction"].item() == pytest.approx(0.5)
    assert out["ratio_max"].item() == pytest.approx(5.0, rel=1e-4)
    out["loss_objective"].backward()
    assert all(g.abs().max() == 0 for g in grads(p.score_head))  # the dual-clipped term is a constant
    # Without the dual clip (GRPO) the same candidate gives rho A = -5 and a gradient.
    p.zero_grad()
    out = GRPOLoss(p, kl_coef=0.0)(group_batch([[0.1, 0.9]], [[-1.0, 0.0]]))
    assert out["loss_objective"].item() == pytest.approx(2.5, rel=1e-5)
    out["loss_objective"].backward()
    assert p.score_head.net[-1].weight.grad.abs().max() > 0


@pytest.mark.parametrize("cls", [RIFTLoss, GRPOLoss])
def test_group_clip_for_positive_advantage(cls):
    p = uniform(planner())
    loss = cls(p, kl_coef=0.0) if cls is GRPOLoss else cls(p)
    # Three candidates, the third invalid (its old logit and advantage are ignored); new: 0.5 / 0.5.
    td = group_batch([[0.1, 0.9, 0.0]], [[1.0, 2.0, 100.0]], valid=[[True, True, False]])
    out = loss(td)
    # rho = 5 -> min(5, 1.2) * 1 = 1.2 (clipped); rho = 0.5556 -> min(0.5556 * 2, 0.8 * 2) = 1.1111.
    expected = -(1.2 + (0.5 / 0.9) * 2.0) / 2
    assert out["loss_objective"].item() == pytest.approx(expected, rel=1e-5)
    assert out["clip_fraction"].item() == pytest.approx(1.0)  # both ratios are outside 1 +- 0.2
    # Only the unclipped candidate moves the policy: with its advantage set to 0 there is no gradient.
    td["group_advantage"] = torch.tensor([[1.0, 0.0, 100.0]])
    loss(td)["loss_objective"].backward()
    assert all(g.abs().max() == 0 for g in grads(p.score_head))


def test_group_loss_means_over_valid_candidates_then_rows():
    p = uniform(planner())
    # Row 0: 2 valid candidates at ratio 1 (old uniform too); row 1: 4 valid, ratio 1.
    td = group_batch([[0.5, 0.5, 0.0, 0.0], [0.25] * 4], [[1.0, 3.0, 0.0, 0.0], [1.0, 1.0, 1.0, 5.0]],
                     valid=[[True, True, False, False], [True] * 4])
    out = RIFTLoss(p)(td)
    assert out["loss_objective"].item() == pytest.approx(-(2.0 + 2.0) / 2, rel=1e-5)
    assert out["ratio_mean"].item() == pytest.approx(1.0, abs=1e-5)
    assert out["kl_old"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["entropy"].item() == pytest.approx((math.log(2) + math.log(4)) / 2, rel=1e-5)


def test_grpo_kl_term_is_rifts_or_the_exact_categorical_kl():
    p = uniform(planner())
    td = group_batch([[0.5, 0.5, 0.0]], [[0.0, 0.0, 0.0]], valid=[[True, True, False]], ref_p=[[0.2, 0.8, 0.3]])
    out = GRPOLoss(p, kl="exact")(td)
    kl = 0.5 * math.log(0.5 / 0.2) + 0.5 * math.log(0.5 / 0.8)  # KL(pi || pi_ref) over the valid pair
    assert out["loss_kl"].item() == pytest.approx(0.2 * kl, rel=1e-5)
    assert out["kl_ref"].item() == pytest.approx(kl, rel=1e-5)
    # RIFT's (the default): F.kl_div(log pi, pi_ref) elementwise, averaged over the 2 valid candidates
    rift = (0.2 * math.log(0.2 / 0.5) + 0.8 * math.log(0.8 / 0.5)) / 2  # KL(pi_ref || pi) / G
    out = GRPOLoss(p)(td)
    assert out["loss_kl"].item() == pytest.approx(0.2 * rift, rel=1e-5)
    elementwise = F.kl_div(torch.log(torch.tensor([0.5, 0.5])), torch.tensor([0.2, 0.8]), reduction="none").mean()
    assert out["loss_kl"].item() == pytest.approx(0.2 * float(elementwise), rel=1e-5)  # torch's, as RIFT calls it
    assert out["kl_ref"].item() == pytest.approx(kl, rel=1e-5)  # the diagnostic stays KL(pi || pi_ref)
    with pytest.raises(ValueError, match="kl='k3'"):
        GRPOLoss(p, kl="k3")
    assert out["loss_objective"].item() == pytest.approx(0.0, abs=1e-7)
    # The helper agrees with torch's KL on random logits, masked candidates included.
    a, b = torch.randn(5, 6), torch.randn(5, 6)
    valid = torch.rand(5, 6) > 0.3
    valid[:, 0] = True
    la, lb = masked_log_softmax(a, valid), masked_log_softmax(b, valid)
    ref = torch.distributions.kl_divergence(torch.distributions.Categorical(logits=la),
                                            torch.distributions.Categorical(logits=lb))
    assert torch.allclose(categorical_kl(la, lb, valid), ref, atol=1e-5)
    with pytest.raises(KeyError, match="ref_logits"):
        GRPOLoss(p)(group_batch([[0.5, 0.5]], [[0.0, 0.0]]))


# ---------------------------------------------------------------------------------------------- PPO / RTR


def ppo_batch(b=2, G=4, old_p=(0.1, 0.25), adv=(1.0, 1.0)):
    td = TensorDict(query=torch.randn(b, G, D), valid=torch.ones(b, G, dtype=torch.bool),
                    action=torch.tensor([0, 1]), action_log_prob=torch.tensor(old_p).log(),
                    embedding=torch.randn(b, D), advantage=torch.tensor(adv)[:, None],
                    value_target=torch.tensor([[1.0], [-2.0]]), teacher_index=torch.tensor([2, 3]), batch_size=[b])
    return td


def test_ppo_clip_ratio_outside_range_gives_no_gradient():
    p = uniform(planner())
    loss = PPOLoss(p, value_net=ValueNet(D, (8,)), entropy_coef=0.0)
    # New policy uniform over 4: 0.25. Row 0: old 0.1 -> ratio 2.5 > 1.2, A > 0: clipped to 1.2.
    # Row 1: old 0.25 -> ratio 1: gain 1.
    out = loss(ppo_batch())
    assert out["loss_objective"].item() == pytest.approx(-(1.2 + 1.0) / 2, rel=1e-5)
    assert out["clip_fraction"].item() == pytest.approx(0.5)
    td = ppo_batch()[:1]
    loss(td)["loss_objective"].backward()
    assert all(g.abs().max() == 0 for g in grads(p.score_head))
    p.zero_grad()
    loss(ppo_batch()[1:])["loss_objective"].backward()
    assert p.score_head.net[-1].weight.grad.abs().max() > 0
    # Ratio below 1 - eps with A < 0 is clipped as well.
    p.zero_grad()
    td = ppo_batch(old_p=(0.9, 0.25), adv=(-1.0, 0.0))[:1]  # ratio 0.28 < 0.8
    out = loss(td)
    assert out["loss_objective"].item() == pytest.approx(0.8, rel=1e-5)  # -min(0.28 * -1, 0.8 * -1)
    out["loss_objective"].backward()
    assert all(g.abs().max() == 0 for g in grads(p.score_head))


def test_ppo_gae_and_value_loss():
    p = uniform(planner())
    vnet = ValueNet(D, (8,))
    with torch.no_grad():
        vnet.net[-1].weight.zero_()
        vnet.net[-1].bias.fill_(2.0)  # V = 2 everywhere
    loss = PPOLoss(p, value_net=vnet, gamma=0.9, lmbda=0.5)
    T = 3
    td = TensorDict(embedding=torch.randn(T, D), batch_size=[T])
    td["next"] = TensorDict(embedding=torch.randn(T, D), reward=torch.tensor([[1.0], [0.0], [3.0]]),
                            done=torch.tensor([[False], [False], [True]]),
                            terminated=torch.tensor([[False], [False], [True]]), batch_size=[T])
    loss.value_estimator(td)
    d0, d1, d2 = 1 + 0.9 * 2 - 2, 0 + 0.9 * 2 - 2, 3 - 2  # delta_t; the last step is terminal (no bootstrap)
    a2 = d2
    a1 = d1 + 0.45 * a2
    a0 = d0 + 0.45 * a1
    assert torch.allclose(td["advantage"].squeeze(-1), torch.tensor([a0, a1, a2]), atol=1e-5)
    assert torch.allclose(td["value_target"].squeeze(-1), torch.tensor([a0, a1, a2]) + 2, atol=1e-5)
    assert loss.value_net is vnet
    # Time is the last batch dim: two slots x T steps give each slot its own GAE.
    two = torch.stack([td.exclude("advantage", "value_target", "state_value", ("next", "state_value"))] * 2)
    two["next", "reward"][1] = 0.0
    loss.value_estimator(two)
    assert torch.allclose(two["advantage"][0], td["advantage"], atol=1e-6)
    rewardless = [-0.2 - 0.45 * 0.2 - 0.45**2 * 2, -0.2 - 0.45 * 2, -2.0]
    assert torch.allclose(two["advantage"][1].squeeze(-1), torch.tensor(rewardless), atol=1e-5)
    b = ppo_batch()
    out = loss(b)
    expected = F.smooth_l1_loss(torch.full((2, 1), 2.0), b["value_target"])
    assert out["loss_critic"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert out["loss_entropy"].item() == pytest.approx(-0.01 * math.log(4), rel=1e-5)


def test_rtr_is_five_ppo_plus_cross_entropy():
    p, vnet = planner(), ValueNet(D, (8,))
    td = ppo_batch()
    ppo = PPOLoss(p, value_net=vnet)(td)
    rtr_loss = RTRLoss(p, value_net=vnet)
    rtr = rtr_loss(td)
    logits = p.score_head(td["query"], td["valid"])
    ce = F.cross_entropy(logits, td["teacher_index"])
    ppo_total = sum(v for k, v in ppo.items() if k.startswith("loss_"))
    rtr_total = sum(v for k, v in rtr.items() if k.startswith("loss_"))
    assert rtr["loss_sft"].item() == pytest.approx(ce.item(), rel=1e-5)
    assert rtr_total.item() == pytest.approx(5.0 * ppo_total.item() + ce.item(), rel=1e-5)
    assert {k for k in rtr.keys() if k.startswith("loss_")} == {"loss_objective", "loss_critic", "loss_entropy",
                                                                 "loss_sft"}


# ---------------------------------------------------------------------------------------------- REINFORCE / RS / SFT


def test_reinforce_sign_and_baseline():
    p = planner()
    q = torch.randn(1, 4, D).expand(2, 4, D).clone()  # the same state twice
    td = TensorDict(query=q, valid=torch.ones(2, 4, dtype=torch.bool), action=torch.tensor([0, 1]),
                    batch_size=[2])
    td["return"] = torch.tensor([3.0, 1.0])
    loss = REINFORCELoss(p)
    out = loss(td)
    logp = masked_log_softmax(p.score_head(q, td["valid"]), td["valid"])
    lp0, lp1 = logp[0, 0], logp[1, 1]
    # baseline = mean return = 2: -(lp0 * (3 - 2) + lp1 * (1 - 2)) / 2
    assert out["loss_objective"].item() == pytest.approx((-(lp0 - lp1) / 2).item(), rel=1e-5)
    assert out["baseline"].item() == pytest.approx(2.0)
    plain = REINFORCELoss(p, baseline="none")(td)
    assert plain["loss_objective"].item() == pytest.approx((-(3 * lp0 + lp1) / 2).item(), rel=1e-5)
    # A gradient step makes the better-than-baseline candidate more likely and the other less.
    opt = torch.optim.SGD(p.score_head.parameters(), lr=0.05)
    loss(td)["loss_objective"].backward()
    opt.step()
    after = masked_log_softmax(p.score_head(q, td["valid"]), td["valid"])
    assert after[0, 0] > lp0 and after[0, 1] < lp1


def test_returns_and_rs_reward_composition():
    reward = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    done = torch.tensor([[False, True, False, False]])
    p = planner()
    td = TensorDict(batch_size=[1, 4])
    td["next"] = TensorDict(reward=reward[..., None], done=done[..., None], batch_size=[1, 4])
    REINFORCELoss(p, gamma=0.5).compute_returns(td)  # returns stop at a done and at the window's end
    assert torch.allclose(td["return"], torch.tensor([[1 + 0.5 * 2, 2.0, 3 + 0.5 * 4, 4.0]]))
    T = 3
    td = TensorDict(batch_size=[1, T])
    td["next"] = TensorDict(reward=torch.tensor([[0.0, 0.0, -15.0]])[..., None],
                            done=torch.tensor([[False, False, True]])[..., None], batch_size=[1, T])
    td["teacher_reward"] = torch.tensor([[-1.0, -2.0, 0.0]])
    RSLoss(p).compute_returns(td)  # r = sparse + 0.2 x teacher = [-0.2, -0.4, -15]
    g2 = -15.0
    g1 = -0.4 + 0.98 * g2
    g0 = -0.2 + 0.98 * g1
    assert torch.allclose(td["return"], torch.tensor([[g0, g1, g2]]), atol=1e-5)
    assert torch.allclose(shaped_reward(torch.tensor(-15.0), torch.tensor(-2.0), 0.2), torch.tensor(-15.4))
    REINFORCELoss(p).compute_returns(td)  # REINFORCE ignores the teacher
    assert torch.allclose(td["return"], torch.tensor([[-15 * 0.98**2, -15 * 0.98, -15.0]]), atol=1e-5)
    # Teacher reward: -|v_teacher - mean speed of the executed candidate|.
    cand = torch.zeros(2, 3, 5, 6)
    cand[..., 4] = torch.tensor([10.0, 20.0, 30.0])[None, :, None]
    cand[1, 2, :, 4], cand[1, 2, :, 5] = 6.0, 8.0  # speed 10 from (vx, vy)
    r = teacher_reward(torch.tensor([22.0, 13.0]), cand, torch.tensor([1, 2]))
    assert torch.allclose(r, torch.tensor([-2.0, -3.0]))


def test_sft_cross_entropy():
    p = planner()
    valid = torch.tensor([[True, True, True, False], [True, True, False, False], [True] * 4])
    td = TensorDict(query=torch.randn(3, 4, D), valid=valid, teacher_index=torch.tensor([2, 0, -1]),
                    batch_size=[3])
    out = SFTLoss(p)(td)
    logits = p.score_head(td["query"], valid)
    ce = F.cross_entropy(logits[:2], td["teacher_index"][:2])  # the unlabelled row is left out
    assert out["loss_sft"].item() == pytest.approx(ce.item(), rel=1e-5)
    assert out["labelled_fraction"].item() == pytest.approx(2 / 3)


# ---------------------------------------------------------------------------------------------- wiring


def full_batch(b=6, G=6):
    td = TensorDict(query=torch.randn(b, G, D), valid=torch.rand(b, G) > 0.2, old_logits=torch.randn(b, G),
                    ref_logits=torch.randn(b, G), group_advantage=torch.randn(b, G),
                    action=torch.zeros(b, dtype=torch.long), action_log_prob=torch.full((b,), -1.5),
                    embedding=torch.randn(b, D), teacher_index=torch.zeros(b, dtype=torch.long),
                    teacher_reward=-torch.rand(b), batch_size=[b])
    td["valid"][:, 0] = True
    td["next"] = TensorDict(embedding=torch.randn(b, D), reward=torch.randn(b, 1),
                            done=torch.zeros(b, 1, dtype=torch.bool), terminated=torch.zeros(b, 1, dtype=torch.bool),
                            batch_size=[b])
    td["next", "done"][-1] = True
    return td


@pytest.mark.parametrize("algo", fine_tuning_algos())
def test_gradients_reach_only_the_trainable_parameters(algo):
    cfg = compose_cfg(f"algo={algo}")
    p = planner()
    loss = make_loss(cfg.algo, p)
    trainable = list(p.score_head.parameters())
    critic = Need.ADVANTAGE in loss.needs  # GAE's value net trains beside the score head (ppo, rtr)
    if critic:
        assert isinstance(loss.value_net, ValueNet)
        trainable += list(loss.value_net.parameters())
    assert {id(x) for x in loss.parameters()} == {id(x) for x in trainable}
    td = full_batch()
    if Need.ADVANTAGE in loss.needs:
        loss.value_estimator(td)
    if Need.RETURNS in loss.needs:
        loss.compute_returns(td)
    out = loss(td)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    assert all(not v.requires_grad for k, v in out.items() if not k.startswith("loss_"))
    total.backward()
    score_grads = [x.grad for x in p.score_head.parameters()]
    assert all(g is not None for g in score_grads) and any(g.abs().sum() > 0 for g in score_grads)
    others = [x for n, x in p.named_parameters() if not n.startswith("score_head.")]
    assert others and all(x.grad is None for x in others)
    if critic:
        assert all(x.grad is not None for x in loss.value_net.parameters())


def test_make_loss_reads_the_config():
    p = planner()
    assert make_loss(compose_cfg("algo=il").algo, p) is None
    rift = make_loss(compose_cfg("algo=rift").algo, p)
    grpo = make_loss(compose_cfg("algo=grpo").algo, p)
    assert type(rift) is RIFTLoss and rift.dual_clip == 3.0 and rift.kl_coef == 0.0
    assert type(grpo) is GRPOLoss and grpo.dual_clip is None and grpo.kl_coef == 0.2
    rtr = make_loss(compose_cfg("algo=rtr").algo, p)
    assert type(rtr) is RTRLoss and rtr.ppo_coef == 5.0 and rtr.clip_epsilon.item() == pytest.approx(0.2)
    assert [m.out_features for m in rtr.value_net.net if isinstance(m, torch.nn.Linear)] == [256, 256, 1]
    rs = make_loss(compose_cfg("algo=rs").algo, p)
    assert type(rs) is RSLoss and rs.teacher_coef == 0.2 and rs.gamma == 0.98
    for algo, act in [("rift", "greedy"), ("ppo", "sample"), ("rs", "sample"), ("rtr", "sample"), ("sft", "greedy"),
                      ("il", "greedy")]:
        assert compose_cfg(f"algo={algo}").algo.act == act
    assert isinstance(make_teacher(compose_cfg("algo=sft").algo, 40, 0.1), Teacher)
    assert make_teacher(compose_cfg("algo=rift").algo, 40, 0.1) is None


NEEDS = {"rift": {Need.GROUP_ADVANTAGE}, "grpo": {Need.GROUP_ADVANTAGE, Need.REF_LOGITS}, "ppo": {Need.ADVANTAGE},
         "reinforce": {Need.RETURNS}, "sft": {Need.TEACHER}, "rtr": {Need.ADVANTAGE, Need.TEACHER},
         "rs": {Need.RETURNS, Need.TEACHER}, "il": set()}


def test_every_fine_tuning_algo_has_its_expected_needs_here():
    """A new algo of conf/algo fails here until its expected needs are written into NEEDS (the specification
    the next test checks its loss and config against)."""
    assert set(fine_tuning_algos()) | {"il"} == set(NEEDS)


@pytest.mark.parametrize("algo", sorted(NEEDS))
def test_each_loss_declares_what_the_trainer_adds(algo):
    """What the trainer computes for a loss comes from the loss's declaration, and the config agrees with
    it: a teacher node where the loss needs one, the real step's reward where it learns from it."""
    cfg = compose_cfg(f"algo={algo}").algo
    assert set(loss_needs(cfg)) == NEEDS[algo]
    assert uses_forward_simulation(cfg) == (Need.GROUP_ADVANTAGE in NEEDS[algo])
    assert (cfg.get("teacher") is not None) == (Need.TEACHER in NEEDS[algo])
    learns_from_real_reward = bool(NEEDS[algo] & {Need.ADVANTAGE, Need.RETURNS})
    assert (cfg.get("step_reward") is not None) == learns_from_real_reward
    if learns_from_real_reward:
        assert cfg.step_reward.name == ("sparse" if algo in ("rtr", "rs") else "dense")


def test_select_action():
    logits = torch.tensor([[0.0, 5.0, 1.0], [2.0, 0.0, 9.0]])
    valid = torch.tensor([[True, True, True], [True, True, False]])
    a, lp = select_action(logits, valid, sample=False)
    assert a.tolist() == [1, 0]
    assert torch.allclose(lp, masked_log_softmax(logits, valid).gather(-1, a[:, None]).squeeze(-1))
    a, _ = select_action(logits.expand(500, 2, 3).reshape(1000, 3), valid.expand(500, 2, 3).reshape(1000, 3),
                         sample=True, generator=torch.Generator().manual_seed(0))
    assert (a.view(500, 2)[:, 1] != 2).all()  # never an invalid candidate
    assert len(set(a.view(500, 2)[:, 0].tolist())) == 3  # sampling explores


# ---------------------------------------------------------------------------------------------- teacher


def road_scene(vehicles, cbv: int, n_lanes: int = 3, width: float = 4.0, limit: float = 30.0, N: int = 8):
    """Straight eastbound road, lane k centred at y = 4k (highway-env's layout); ``vehicles`` = list of
    (x, y, speed[, yaw]); vehicle 0 is the AV; padded to N agents. One history frame."""
    rows = [(*v, 0.0)[:4] for v in vehicles]
    agents = torch.zeros(N, 1, 8)
    for i, (x, y, v, yaw) in enumerate(rows):
        agents[i, 0] = torch.tensor([x, y, yaw, v, 5.0, 2.0, 0.0, 0.0])
    valid = torch.zeros(N, 1, dtype=torch.bool)
    valid[: len(rows)] = True
    role = torch.full((N,), ROLE_PAD)
    role[: len(rows)] = ROLE_BACKGROUND
    role[0], role[cbv] = ROLE_AV, ROLE_CBV
    lanes = torch.stack([torch.tensor([[-200.0, width * k], [800.0, width * k]]) for k in range(n_lanes)])
    ids = torch.arange(n_lanes)
    return Scene(
        agents=agents, agent_valid=valid, role=role, cbv_slot=torch.where(role == ROLE_CBV, 0, -1),
        agent_id=torch.where(role != ROLE_PAD, torch.arange(N), -1), lanes=lanes,
        lane_point_valid=torch.ones(n_lanes, 2, dtype=torch.bool), lane_valid=torch.ones(n_lanes, dtype=torch.bool),
        lane_width=torch.full((n_lanes,), width), lane_speed_limit=torch.full((n_lanes,), limit),
        lane_left=torch.where(ids > 0, ids - 1, -1), lane_right=torch.where(ids < n_lanes - 1, ids + 1, -1),
        lane_successor=torch.full((n_lanes,), -1), lane_branches=torch.full((n_lanes, MAX_BRANCHES), -1),
        lane_s0=torch.zeros(n_lanes), lane_length=torch.full((n_lanes,), 1000.0), time=torch.tensor(0.0), batch_size=[],
    )


AV_FAR = (-180.0, 0.0, 20.0)  # the AV, far behind on lane 0


def test_teacher_free_road_keeps_lane_at_desired_speed():
    scene = road_scene([AV_FAR, (0.0, 4.0, 22.5)], cbv=1)
    dec = Teacher(horizon=40).decide(scene, torch.tensor(1))
    assert dec.lane.item() == 1 and not dec.change
    assert dec.speed.item() == pytest.approx(22.5, abs=1e-3)  # 0.75 x 30 m/s
    # Slower than desired on a free road: IDM accelerates towards it.
    slow = Teacher(horizon=40).decide(road_scene([AV_FAR, (0.0, 4.0, 15.0)], cbv=1), torch.tensor(1))
    assert slow.lane.item() == 1 and 15.0 < slow.speed.item() < 22.5 and slow.acceleration.item() > 0


def test_teacher_slow_leader_free_adjacent_lane_changes_lane():
    # Leader 30 m ahead at 15 m/s; the left lane is blocked by a car alongside, the right lane is free.
    scene = road_scene([AV_FAR, (0.0, 4.0, 22.5), (30.0, 4.0, 15.0), (2.0, 0.0, 22.5)], cbv=1)
    dec = Teacher(horizon=40).decide(scene, torch.tensor(1))
    assert dec.change and dec.lane.item() == 2
    assert dec.mobil.tolist() == [False, True]
    assert dec.speed.item() == pytest.approx(22.5, abs=1e-2)  # free road on the new lane
    # Mirror image: the right lane blocked, the left one free -> left.
    scene = road_scene([AV_FAR, (0.0, 4.0, 22.5), (30.0, 4.0, 15.0), (2.0, 8.0, 22.5)], cbv=1)
    assert Teacher().decide(scene, torch.tensor(1)).lane.item() == 0


def test_teacher_slow_leader_blocked_lanes_keeps_lane_and_follows():
    # Leader at 15 m/s at IDM's equilibrium gap for 15 m/s (36.3 m); left: a faster car 6 m behind (it would
    # have to brake hard), right: a car alongside just ahead.
    vehicles = [AV_FAR, (0.0, 4.0, 15.0), (36.3, 4.0, 15.0), (-6.0, 0.0, 20.0), (3.0, 8.0, 15.0)]
    dec = Teacher(horizon=40).decide(road_scene(vehicles, cbv=1), torch.tensor(1))
    assert not dec.change and dec.lane.item() == 1 and dec.mobil.tolist() == [False, False]
    assert dec.speed.item() == pytest.approx(15.0, abs=0.3)
    # Same leader, nobody around: overtaking pays off.
    dec = Teacher(horizon=40).decide(road_scene(vehicles[:3], cbv=1), torch.tensor(1))
    assert dec.change


def test_teacher_is_batched():
    scenes = [
        road_scene([AV_FAR, (0.0, 4.0, 22.5), (30.0, 4.0, 15.0), (2.0, 0.0, 22.5)], cbv=1),
        road_scene([AV_FAR, (0.0, 4.0, 15.0), (36.3, 4.0, 15.0), (-6.0, 0.0, 20.0), (3.0, 8.0, 15.0)], cbv=1),
        road_scene([AV_FAR, (0.0, 4.0, 22.5), (10.0, 8.0, 30.0), (-50, 0.0, 25.0), (0.0, 0.0, 1.0)], cbv=2),
    ]
    teacher = Teacher()
    one = [teacher.decide(s, torch.tensor(c)) for s, c in zip(scenes, [1, 1, 2], strict=True)]
    many = teacher.decide(torch.stack(scenes), torch.tensor([1, 1, 2]))
    assert many.lane.tolist() == [d.lane.item() for d in one]
    assert torch.allclose(many.speed, torch.stack([d.speed for d in one]))
    # One unbatched scene, several CBVs.
    both = teacher.decide(scenes[2], torch.tensor([[1, 2]]))
    assert both.lane.shape == (1, 2) and both.lane[0, 1] == one[2].lane


def test_idm_and_mobil_match_highway_env():
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle

    rng = np.random.default_rng(0)
    network = RoadNetwork.straight_road_network(3, start=-200.0, length=1000.0, speed_limit=30.0)
    teacher = Teacher(horizon=1)
    agree = 0
    for _ in range(25):
        road = Road(network=network)
        spec = [(-180.0, 0.0, 20.0), (0.0, 4.0 + rng.uniform(-0.5, 0.5), rng.uniform(8, 30))]
        for _ in range(5):
            spec.append((rng.uniform(-40, 60), 4.0 * rng.integers(0, 3) + rng.uniform(-0.5, 0.5), rng.uniform(8, 30)))
        vehicles = [IDMVehicle(road, np.array([x, y]), heading=0.0, speed=v, target_speed=22.5) for x, y, v in spec]
        road.vehicles.extend(vehicles)
        cbv = vehicles[1]
        expected = [cbv.mobil(lane) for lane in network.side_lanes(cbv.lane_index)]
        dec = teacher.decide(road_scene(spec, cbv=1), torch.tensor(1))
        assert dec.mobil.tolist() == expected
        front, rear = road.neighbour_vehicles(cbv)
        a_hw = cbv.acceleration(cbv, front, rear)
        if front is not None:
            gap = front.position[0] - cbv.position[0]
            dv = cbv.speed - front.speed
            ours = idm_acceleration(torch.tensor(cbv.speed), torch.tensor(22.5), torch.tensor(gap),
                                    torch.tensor(dv), torch.tensor(True))
        else:
            ours = idm_acceleration(torch.tensor(cbv.speed), torch.tensor(22.5), torch.tensor(1.0),
                                    torch.tensor(0.0), torch.tensor(False))
        assert ours.item() == pytest.approx(a_hw, rel=1e-4, abs=1e-4)
        agree += any(expected)
    assert 3 <= agree <= 22  # both outcomes occur among the random scenes


def test_teacher_candidate_picks_the_target_lane_mode_with_closest_speed():
    R, Nl, T = 3, 2, 5
    speeds = torch.tensor([[10.0, 20.0], [14.0, 25.0], [21.0, 30.0]])  # [R, Nl]
    cand = torch.zeros(2, R * Nl, T, 6)
    cand[..., 4] = speeds.reshape(-1)[None, :, None]
    ref_index = torch.tensor([[1, 0, 2], [1, -1, 2]])  # references: current lane 1, left 0, right 2
    valid = torch.tensor([[True] * 6, [True, True, False, False, True, True]])
    # Row 0: target lane 0 (reference 1), 22 m/s -> mode (1, 1) = index 3 (25 m/s beats 14; 21 is another lane).
    # Row 1: target lane 0 is missing from the references -> closest valid speed overall: 21 (index 4).
    idx = teacher_candidate(torch.tensor([0, 0]), torch.tensor([22.0, 22.0]), cand, ref_index, valid)
    assert idx.tolist() == [3, 4]
    idx = teacher_candidate(torch.tensor([2, 1]), torch.tensor([29.0, 12.0]), cand, ref_index, valid)
    assert idx.tolist() == [5, 0]
    none = teacher_candidate(torch.tensor([1]), torch.tensor([5.0]), cand[:1], ref_index[:1],
                             torch.zeros(1, 6, dtype=torch.bool))
    assert none.tolist() == [-1]


def test_teacher_labels_the_planner_candidates_of_a_featurized_scene():
    from forsim.features import featurize

    cfg = compose_cfg()
    scene = road_scene([AV_FAR, (0.0, 4.0, 22.5), (30.0, 4.0, 15.0), (2.0, 0.0, 22.5)], cbv=1)
    center = torch.tensor([1])
    batch = torch.stack([scene])
    f = featurize(batch, center, cfg.model)
    out = planner()(f)
    G = out["valid"][0].numel()
    dec = Teacher().decide(batch, center)
    cand = out["trajectories"].flatten(1, 2)  # [1, G, T, 6], reference-major
    idx = teacher_candidate(dec.lane, dec.speed, cand, f["ref_index"], out["valid"].flatten(1))
    assert f["ref_index"][0].tolist() == [1, 0, 2]  # current lane, left, right
    assert dec.lane.item() == 2 and 0 <= idx.item() < G
    assert f["ref_index"][0, idx.item() // 2].item() == 2  # n_lon = 2: the chosen mode is on the right lane
