"""The rules of ``model.*`` (``conf/model/*.yaml``): the planner's and the predictor's sizes (their constructors
check them: :class:`forsim.models.planner.Planner`, :class:`forsim.models.predictor.Predictor`) and what the
featurizer reads (:func:`forsim.features.featurize`). Apart from the networks' modules, which import torch, so
that the config check reads them at once (:mod:`forsim.checks`)."""

from __future__ import annotations

from forsim.checks import Rules, lookup

MAX_REFERENCES = 3  # the reference lines: the current lane and its left and right neighbours
PLANNER_SIZES = ("d_model", "n_heads", "encoder_layers", "decoder_layers", "n_ref", "n_lon", "horizon",
                 "history_frames", "ffn_ratio")
PREDICTOR_SIZES = ("d_model", "n_heads", "encoder_layers", "ffn_ratio")
FEATURE_SIZES = ("n_neighbors", "n_lanes", "lane_points", "ref_points")  # whole numbers
FEATURE_SPACINGS = ("lane_spacing", "ref_spacing")  # [m]


def _heads(r: Rules, d_model, n_heads) -> None:
    if d_model and n_heads and d_model % n_heads:
        r.add(f"{r.key('d_model')}={d_model} is not divisible by {r.key('n_heads')}={n_heads}")


def planner_problems(args, key: str = "model") -> list[str]:
    """What is wrong with the planner's sizes ``args`` (``cfg.model``, or the constructor's arguments)."""
    r = Rules(args, key)
    sizes = {name: r.whole(name) for name in PLANNER_SIZES}
    r.positive("ref_spacing")
    _heads(r, sizes["d_model"], sizes["n_heads"])
    if sizes["n_ref"] and sizes["n_ref"] > MAX_REFERENCES:
        r.add(f"{r.key('n_ref')}={sizes['n_ref']}: reference lines are the current, left and right lanes, so at "
              f"most {MAX_REFERENCES}")
    return r.problems


def predictor_problems(sizes, key: str = "model.predictor", shared=None, shared_key: str = "model") -> list[str]:
    """What is wrong with the predictor's own sizes ``sizes`` (``cfg.model.predictor``) and, given ``shared``,
    with the ``horizon`` and ``history_frames`` it shares with the planner (``cfg.model``'s: the config check
    reads them in :func:`planner_problems`)."""
    r = Rules(sizes, key)
    values = {name: r.whole(name) for name in PREDICTOR_SIZES}
    _heads(r, values["d_model"], values["n_heads"])
    if shared is None:
        return r.problems
    s = Rules(shared, shared_key)
    for name in ("horizon", "history_frames"):
        s.whole(name)
    return r.problems + s.problems


def feature_problems(cfg_model, key: str = "model") -> list[str]:
    """What is wrong with the featurizer's sizes in ``cfg.model``."""
    r = Rules(cfg_model, key)
    for name in FEATURE_SIZES:
        r.whole(name)
    for name in FEATURE_SPACINGS:
        r.positive(name)
    return r.problems


def model_problems(cfg_model, key: str = "model") -> list[str]:
    """Every rule of ``cfg.model``: the planner's, the predictor's (``model.predictor``) and the featurizer's
    (``ref_spacing`` is the planner's and the featurizer's: reported once)."""
    problems = (planner_problems(cfg_model, key) + feature_problems(cfg_model, key)
                + predictor_problems(lookup(cfg_model, "predictor"), f"{key}.predictor"))
    return list(dict.fromkeys(problems))
