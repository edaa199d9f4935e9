"""Planner and predictor: shapes, masks, score-head-only training, blocking, the predictor loss."""

import pytest
import torch
from tensordict import TensorDict

import forsim.models.planner as planner_module
from forsim.features import featurize
from forsim.models import Planner, Predictor, ScoreHead, predictor_loss
from forsim.models.planner import MASKED_LOGIT, anchor_trajectories
from forsim.pretrain import fit_lon_accel

from .conftest import compose_cfg, varied_heads
from .test_features import TRAFFIC, make_scene, stacked_scenes


@pytest.fixture(scope="module")
def cfg():
    return compose_cfg("model=small").model


def features(cfg):
    scenes, centers = stacked_scenes()
    # Scene 1 has 3 lanes: centre 2 (x = -20, y = 8.3) is on its last lane (no right neighbour).
    return featurize(torch.stack(scenes), centers, cfg)


def test_planner_shapes_and_masks(cfg):
    torch.manual_seed(0)
    planner = Planner.from_cfg(cfg)
    f = features(cfg)
    R, Nl, T, D = cfg.n_ref, cfg.n_lon, cfg.horizon, cfg.d_model
    out = planner(f)
    assert out.batch_size == torch.Size([3])
    assert out["trajectories"].shape == (3, R, Nl, T, 6) and out["logits"].shape == (3, R, Nl)
    assert out["query"].shape == (3, R, Nl, D) and out["embedding"].shape == (3, D)
    assert torch.isfinite(out["trajectories"]).all() and torch.isfinite(out["embedding"]).all()
    heading = out["trajectories"][..., 2:4].norm(dim=-1)
    torch.testing.assert_close(heading, torch.ones_like(heading))
    missing = ~f["ref_mask"]
    assert missing.any() and not missing.all()
    assert torch.equal(out["valid"], f["ref_mask"][..., None].expand(3, R, Nl))
    assert torch.all(out["logits"][missing] == MASKED_LOGIT)
    assert torch.all(out["logits"][~missing] > MASKED_LOGIT / 2)
    # Any batch shape; a single pair has none.
    grid = featurize(torch.stack(stacked_scenes()[0]).unsqueeze(1).expand(3, 2), torch.tensor([[1, 0]] * 3), cfg)
    assert planner(grid)["trajectories"].shape == (3, 2, R, Nl, T, 6)
    single = planner(f[0])
    assert single.batch_size == torch.Size([]) and single["logits"].shape == (R, Nl)
    torch.testing.assert_close(single["logits"], out["logits"][0], atol=1e-5, rtol=0)


def test_paper_size_and_constructor(cfg):
    paper = compose_cfg("model=paper").model
    planner = Planner.from_cfg(paper)
    out = planner(featurize(make_scene(TRAFFIC), torch.tensor(1), paper))
    assert out["trajectories"].shape == (3, 12, 40, 6) and out["embedding"].shape == (128,)
    assert len(planner.encoder.layers) == 4 and len(planner.decoder) == 4
    explicit = Planner(d_model=32, n_heads=2, encoder_layers=1, decoder_layers=1, n_ref=3, n_lon=2, horizon=8)
    assert explicit(featurize(make_scene(TRAFFIC), torch.tensor(1), cfg))["trajectories"].shape == (3, 2, 8, 6)


def test_only_score_head_changes_when_trained_alone(cfg):
    torch.manual_seed(0)
    planner = Planner.from_cfg(cfg).train()
    assert isinstance(planner.score_head, ScoreHead)
    f = features(cfg)
    before = {k: v.detach().clone() for k, v in planner.state_dict().items()}
    opt = torch.optim.AdamW(planner.score_head.parameters(), lr=1e-2)
    out = planner(f)
    logp = torch.log_softmax(out["logits"].flatten(1), dim=-1)
    loss = -logp[:, 0].mean()  # push every state towards candidate (0, 0)
    loss.backward()
    opt.step()
    changed = {k for k, v in planner.state_dict().items() if not torch.equal(v, before[k])}
    head = {f"score_head.{k}" for k in planner.score_head.state_dict()}
    assert changed == head
    # Other parameters did get gradients: it is the optimizer that keeps them fixed.
    assert planner.encoder.lane.local.weight.grad.abs().sum() > 0


def test_blocked_forward_matches_unblocked(cfg, monkeypatch):
    torch.manual_seed(0)
    planner = Planner.from_cfg(cfg)
    f = features(cfg)
    whole = planner(f)
    (whole["logits"].sum() + whole["trajectories"].sum()).backward()
    grads = {k: p.grad.clone() for k, p in planner.named_parameters()}
    planner.zero_grad()
    monkeypatch.setattr(planner_module, "BLOCK_ELEMENTS", 1)  # one scene per block
    blocked = planner(f)
    (blocked["logits"].sum() + blocked["trajectories"].sum()).backward()
    torch.testing.assert_close(blocked["trajectories"], whole["trajectories"])
    torch.testing.assert_close(blocked["logits"], whole["logits"])
    for k, p in planner.named_parameters():
        torch.testing.assert_close(p.grad, grads[k], msg=k)


def test_reduce_sees_each_block_and_its_features(cfg, monkeypatch):
    """``planner(f, reduce=fn)`` keeps ``fn(block features, block outputs)`` for every block: the same
    as ``fn`` on the whole batch (the forward simulation selects candidates that way)."""
    torch.manual_seed(0)
    planner = varied_heads(Planner.from_cfg(cfg)).eval()
    f = features(cfg)
    f["tag"] = torch.arange(3.0)

    def best(part, out):
        pick = out["logits"].flatten(-2).argmax(-1)
        traj = out["trajectories"].flatten(-4, -3)[torch.arange(len(pick)), pick]
        return TensorDict(traj=traj, tag=part["tag"], batch_size=part.batch_size)

    with torch.no_grad():
        whole = best(f, planner(f))
        monkeypatch.setattr(planner_module, "BLOCK_ELEMENTS", 1)  # one scene per block
        blocked = planner(f, reduce=best)
    assert blocked.batch_size == torch.Size([3])
    torch.testing.assert_close(blocked["traj"], whole["traj"])
    torch.testing.assert_close(blocked["tag"], f["tag"])


def test_axial_attention_equals_attention_along_that_axis():
    torch.manual_seed(0)
    attn = planner_module.Attention(16, 4).eval()
    x = torch.randn(5, 3, 4, 16)
    mask = torch.rand(5, 3) > 0.4
    mask[:, 0] = True
    with torch.no_grad():
        # Along the 3 references (keys masked), per mode: as [B * 4, 3, D] sequences.
        seq = x.transpose(1, 2).reshape(20, 3, 16)
        ref = attn(seq, key_mask=mask.repeat_interleave(4, dim=0)).view(5, 4, 3, 16).transpose(1, 2)
        torch.testing.assert_close(attn.axial(x, 1, mask[:, None, :, None, None]), ref)
        # Along the 4 modes, per reference.
        torch.testing.assert_close(attn.axial(x, 2), attn(x.reshape(15, 4, 16)).view(5, 3, 4, 16))


def test_agent_encoder_reads_the_newest_frames_and_pads_a_short_history():
    torch.manual_seed(0)
    enc = planner_module.AgentEncoder(16, frames=4).eval()
    x = torch.randn(2, 3, 6, planner_module.AGENT_FEATURES)
    valid = torch.ones(2, 3, 6, dtype=torch.bool)
    with torch.no_grad():
        # Frames older than the newest 4 change nothing.
        older = x.clone()
        older[:, :, :2] = 99.0
        torch.testing.assert_close(enc(older, valid), enc(x, valid))
        # A 2-frame history reads as 4 frames whose 2 oldest are missing.
        missing = valid[:, :, -4:].clone()
        missing[:, :, :2] = False
        torch.testing.assert_close(enc(x[:, :, -2:], valid[:, :, -2:]), enc(x[:, :, -4:], missing))
        # Time order matters (the frames are stacked, not pooled).
        assert not torch.allclose(enc(x.flip(2), valid), enc(x, valid))


def test_predictor_has_its_own_sizes(cfg):
    predictor = Predictor.from_cfg(cfg)
    assert predictor.d_model == cfg.predictor.d_model != cfg.d_model
    assert len(predictor.encoder.layers) == cfg.predictor.encoder_layers


def _straight_refs(offsets, points=40, spacing=5.0):
    """Straight reference lines along +x at lateral ``offsets`` [m] (agent frame), from x = 0."""
    xs = torch.arange(points) * spacing
    refs = torch.stack([torch.stack([xs, torch.full_like(xs, o), torch.ones_like(xs), torch.zeros_like(xs)], -1)
                        for o in offsets])
    return refs[None], torch.ones(1, len(offsets), points, dtype=torch.bool)


def test_anchor_trajectories_follow_the_reference_line_at_each_acceleration():
    T, dt, tau = 40, 0.1, 0.8
    refs, pv = _straight_refs([0.0, 3.5, -3.5])
    mask = torch.tensor([[True, True, False]])  # the right line is missing
    accel = torch.tensor([-3.0, 0.0, 1.0])
    out = anchor_trajectories(refs, pv, mask, torch.tensor([10.0]), accel, T, dt, 5.0, tau)
    assert out.shape == (1, 3, 3, T, 6)
    t = torch.arange(1, T + 1) * dt
    # Current line, no acceleration: exactly constant velocity along x.
    cv = torch.stack([10 * t, 0 * t, 1 + 0 * t, 0 * t, 10 + 0 * t, 0 * t], -1)
    torch.testing.assert_close(out[0, 0, 1], cv)
    # +1 m/s^2: x = v t + t^2 / 2 (trapezoidal distance, exact for constant acceleration).
    torch.testing.assert_close(out[0, 0, 2, :, 0], 10 * t + 0.5 * t**2)
    # -3 m/s^2 stops after 3.33 s at 16.7 m and stays there, never backwards.
    x = out[0, 0, 0, :, 0]
    assert (x.diff() >= -1e-6).all() and abs(x[-1].item() - 10**2 / 6) < 0.1 and out[0, 0, 0, -1, 4] == 0
    # The left line: a lane change whose lateral offset decays as exp(-t / tau).
    torch.testing.assert_close(out[0, 1, 1, :, 1], 3.5 * (1 - torch.exp(-t / tau)))
    assert (out[0, 1, 1, :, 3] > 0).all()  # heading to the left while it moves over
    torch.testing.assert_close(out[0, 1, 1, :, 2:4].norm(dim=-1), torch.ones(T))
    # The missing line gets constant velocity (every mode), along the agent's own heading.
    for k in range(3):
        torch.testing.assert_close(out[0, 2, k], cv)
    # A line whose first points are missing (a lane starting ahead) is extended straight back to them.
    late = pv.clone()
    late[0, 1, :3] = False
    shifted = anchor_trajectories(refs * late[..., None], late, mask, torch.tensor([10.0]), accel, T, dt, 5.0, tau)
    torch.testing.assert_close(shifted, out)
    # A vehicle rolling backwards (highway-env allows it after hard braking): anchors from standstill.
    back = anchor_trajectories(refs, pv, mask, torch.tensor([-0.5]), accel, T, dt, 5.0, tau)
    assert torch.isfinite(back).all() and (back[0, 0, :, :, 0] >= 0).all()
    assert back[0, 0, 2, -1, 0] > 0 and back[0, 0, 0, -1, 0] == 0


def test_untrained_planner_proposes_its_anchors(cfg):
    planner = Planner.from_cfg(cfg).eval()
    f = features(cfg)
    with torch.no_grad():
        out = planner(f)
        torch.testing.assert_close(out["trajectories"], planner.anchors(f))
    # Distinct longitudinal modes from the start (not one constant-velocity motion for all).
    assert (out["trajectories"][:, 0, 0, -1, 0] < out["trajectories"][:, 0, -1, -1, 0]).all()


def test_fit_lon_accel_finds_the_acceleration_clusters():
    T, dt = 40, 0.1
    t = torch.arange(1, T + 1) * dt
    g = torch.Generator().manual_seed(0)
    a = torch.cat([torch.full((300,), 0.0), torch.full((50,), -2.0), torch.full((50,), 1.0)])
    a = a + 0.01 * torch.randn(len(a), generator=g)
    speed = 20 + 5 * torch.rand(len(a), generator=g)
    target = torch.zeros(len(a), T, 6)
    target[..., 0] = speed[:, None] * t + 0.5 * a[:, None] * t**2
    centres = fit_lon_accel(target, speed, 3, dt)
    torch.testing.assert_close(centres, torch.tensor([-2.0, 0.0, 1.0]), atol=0.01, rtol=0)
    assert fit_lon_accel(target, speed, 1, dt).shape == (1,)


def test_predictor_shapes_and_frames(cfg):
    torch.manual_seed(0)
    predictor = Predictor.from_cfg(cfg)
    f = features(cfg)
    out = predictor(f)
    K = cfg.n_neighbors
    assert out["trajectories"].shape == (3, K, cfg.horizon, 6)
    assert torch.equal(out["valid"], f["neighbor_mask"])
    assert torch.all(out["trajectories"][~out["valid"]] == 0)
    assert torch.isfinite(out["trajectories"]).all()
    # An untrained predictor starts near constant velocity from each neighbour's current pose.
    now = f["neighbors"][..., -1, :]
    first = out["trajectories"][..., 0, :2]
    dist = (first - now[..., :2]).norm(dim=-1)[out["valid"]]
    assert dist.max() < 25.0
    loss = predictor_loss(out["trajectories"], out["trajectories"][..., :10, :].detach() + 1.0,
                          f["neighbor_mask"][..., None].expand(3, K, 10), dt=0.1)
    loss["loss"].backward()
    assert all(p.grad is not None for p in predictor.parameters())


def test_predictor_loss_hand_computed():
    dt = 0.5
    # Agent 0: positions x = 0, 1, 2, 3 (central difference 2 m/s), velocities 1, 1, 2, 4 m/s.
    pred = torch.zeros(2, 4, 6)
    pred[0, :, 0] = torch.tensor([0.0, 1.0, 2.0, 3.0])
    pred[0, :, 2] = 1.0
    pred[0, :, 4] = torch.tensor([1.0, 1.0, 2.0, 4.0])
    pred[1] = torch.randn(4, 6) * 100  # agent 1 has no valid target: ignored by every term
    target = pred[:, :2].clone()
    target[0, 0, 0] += 3.0  # |error| 3 -> SmoothL1 2.5
    target[0, 1] += 50.0  # masked
    valid = torch.tensor([[True, False], [False, False]])
    out = predictor_loss(pred, target, valid, dt)
    anchor = 2.5 / 6  # one valid point, 6 features
    kin = (0.5 + 0.0 + 0.0 + 0.0) / 4  # t = 1: vx 1 vs 2 -> 0.5; t = 2: 2 vs 2; vy 0 vs 0
    smooth = (0 + 1 + 2) / 3 + (1 + 1) / 2  # |dv| = 0, 1, 2; |d2v| = 1, 1
    assert out["loss_anchor"].item() == pytest.approx(anchor)
    assert out["loss_kin"].item() == pytest.approx(kin)
    assert out["loss_smooth"].item() == pytest.approx(smooth)
    assert out["loss"].item() == pytest.approx(1.0 * anchor + 0.5 * kin + 0.5 * smooth)
    weighted = predictor_loss(pred, target, valid, dt, w_anchor=2.0, w_kin=0.0, w_smooth=1.0)
    assert weighted["loss"].item() == pytest.approx(2.0 * anchor + smooth)
    # Batch dims in front are fine, and a fully masked batch gives zeros, not NaN.
    batched = predictor_loss(pred.expand(3, 2, 4, 6), target.expand(3, 2, 2, 6), valid.expand(3, 2, 2), dt)
    assert batched["loss"].item() == pytest.approx(out["loss"].item())
    empty = predictor_loss(pred, target, torch.zeros_like(valid), dt)
    assert empty["loss"].item() == 0.0


@pytest.mark.slow
def test_bench_planner_prints_fraction_last(capsys):
    from forsim.bench import __main__ as bench

    bench.main(["planner", "--batches", "1,3", "--threads", "1"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("planner (featurize + forward) achieved FLOP/s over fp32 matmul rate at batch 3:")
    assert 0.0 < float(last.rsplit(":", 1)[1]) < 1.0


def _pad_columns(f, extra: int = 3):
    """``f`` with ``extra`` more neighbour, lane and lane-point slots, all padding."""
    import torch.nn.functional as F_

    out = dict(f.items())
    for key, dim in (("neighbors", 1), ("neighbor_valid", 1), ("neighbor_mask", 1), ("neighbor_index", 1),
                     ("lanes", 1), ("lane_point_valid", 1), ("lane_mask", 1), ("lane_attr", 1), ("lane_index", 1)):
        x = out[key]
        pad = [0, 0] * (x.dim() - 1 - dim) + [0, extra]
        out[key] = F_.pad(x, pad, value=-1 if key.endswith("index") else 0)
    for key in ("lanes", "lane_point_valid"):
        x = out[key]
        out[key] = F_.pad(x, [0, 0] * (x.dim() - 3) + [0, extra], value=0)
    return f.__class__(out, batch_size=f.batch_size)


def test_padding_slots_change_no_output(cfg):
    torch.manual_seed(0)
    planner = varied_heads(Planner.from_cfg(cfg)).eval()
    predictor = varied_heads(Predictor.from_cfg(cfg)).eval()
    f = features(cfg)
    padded = _pad_columns(f)
    assert padded["lanes"].shape[1] == f["lanes"].shape[1] + 3
    with torch.no_grad():
        a, b = planner(f), planner(padded)
        for key in ("trajectories", "logits", "embedding"):
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-5)
        p, q = predictor(f), predictor(padded)
    K = f["neighbors"].shape[1]
    torch.testing.assert_close(p["trajectories"], q["trajectories"][:, :K], rtol=1e-5, atol=1e-5)
    assert q["trajectories"].shape[1] == K + 3 and not q["valid"][:, K:].any()
