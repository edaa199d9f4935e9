"""forsim.claims on hand-made sweep folders: the verdict logic on paired differences."""

from __future__ import annotations

import numpy as np
import pytest

from forsim.claims import (
    CONSTANT,
    CONTRADICTED,
    INCONCLUSIVE,
    SUPPORTED,
    claim_verdict,
    judge_all,
    main,
    part_verdict,
)
from forsim.tables import find_runs
from forsim.tables.stats import Estimate

from .test_tables import make_run_with_episodes

SEEDS = (0, 1, 2)
N = 6  # evaluation episodes per run
RIFT_SIM = ("rift", "trajectory_tracking", "constant_action")
FORSIM_SIM = ("rift", "aligned", "stepwise")


def episodes(seed: int, base: float, spread: float) -> np.ndarray:
    """Per-episode values that vary over the scenarios (the same for every row of a seed)."""
    return base + spread * np.random.default_rng(seed).uniform(-1.0, 1.0, N)


def write_main_sweep(sweep, forsim_br=None):
    """IL, RIFT and ForSim, three seeds of six paired evaluation episodes:

    - ForSim's CPK is RIFT's - 2 on every episode, its RP RIFT's, its UC RIFT's - 1: C1 supported;
    - RIFT's R is IL's - 1 on every episode: its C4 contradicted;
    - ForSim's R is IL's + 3, - 3, + 2, - 2, + 1, - 1: its C4 inconclusive."""
    for seed in SEEDS:
        cpk, rp, uc, r = episodes(seed, 8.0, 3.0), episodes(seed + 10, 600.0, 200.0), episodes(seed + 20, 40.0, 10.0), \
            episodes(seed + 30, 5.0, 2.0)
        noise = np.array([3.0, -3.0, 2.0, -2.0, 1.0, -1.0])
        runs = {"il": (("il", "aligned", "stepwise"), {"CPK": cpk + 1, "RP": rp, "UC": uc, "R": r}),
                "rift": (RIFT_SIM, {"CPK": cpk, "RP": rp, "UC": uc, "R": r - 1.0}),
                "forsim": (FORSIM_SIM, {"CPK": cpk - 2.0, "RP": rp, "UC": uc - 1.0, "R": r + noise,
                                        **({"BR": forsim_br} if forsim_br is not None else {"BR": np.zeros(N)})})}
        for name, (choices, values) in runs.items():
            make_run_with_episodes(sweep / f"{name}_s{seed}", *choices, seed, values)


def verdicts(sweep) -> dict[str, str]:
    groups, _ = judge_all(find_runs([sweep]))
    assert len(groups) == 1 and groups[0].seeds == list(SEEDS)
    return {res.claim.key: res.verdict for res in groups[0].results}


def test_supported_contradicted_inconclusive_and_not_testable(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    write_main_sweep(sweep)
    found = verdicts(sweep)
    assert found["C1"] == SUPPORTED
    assert found["C4 rift"] == CONTRADICTED
    assert found["C4 forsim"] == INCONCLUSIVE
    assert found["C2"] == "not testable (missing rows: Perfect Tracking*, Max-Likelihood, Mode-Consistent)"
    assert found["C3"] == "not testable (missing rows: Constant-Action, Single-Prediction)"
    assert found["C4 ppo"] == "not testable (missing rows: PPO-Pluto)"
    assert "C4 idm" not in found and "C4 il_matched" not in found  # reference rows optimise nothing

    assert main([str(sweep), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    written = (tmp_path / "out" / "claims.md").read_text()
    assert written.strip() == printed.strip()
    c1 = next(line for line in written.splitlines() if line.startswith("| C1:"))
    assert "**supported**" in c1
    assert "CPK: ForSim-Pluto (ours) - RIFT-Pluto = -2.00 [-2.00, -2.00]: supported" in c1
    assert "RP: ForSim-Pluto (ours) - 0.95 x RIFT-Pluto = +" in c1
    assert "## env=highway, budget=small (seeds 0, 1, 2)" in written


def test_lowest_among_is_pairwise_and_a_br_of_zero(tmp_path):
    # Table II complete: the other three centre paradigms have a CPK 3 above Trajectory-Aligned's
    # (ForSim's runs), Trajectory Tracking* (RIFT's runs) 2 above.
    sweep = tmp_path / "sweep"
    write_main_sweep(sweep)
    others = {"perfect_tracking": ("rift", "perfect_tracking", "constant_action"),
              "max_likelihood": ("rift", "max_likelihood", "stepwise"),
              "mode_consistent": ("rift", "mode_consistent", "stepwise")}
    for name, choices in others.items():
        for seed in SEEDS:
            make_run_with_episodes(sweep / f"{name}_s{seed}", *choices, seed, {"CPK": episodes(seed, 8.0, 3.0) + 1.0})
    assert verdicts(sweep)["C2"] == SUPPORTED  # BR 0 on every episode: observed 0, interval [0, 0]

    # Blocked in half of Trajectory-Aligned's evaluation episodes: the BR interval lies above 0.
    blocked = tmp_path / "blocked"
    write_main_sweep(blocked, forsim_br=np.array([100.0, 0.0] * (N // 2)))
    for name, choices in others.items():
        for seed in SEEDS:
            make_run_with_episodes(blocked / f"{name}_s{seed}", *choices, seed,
                                   {"CPK": episodes(seed, 8.0, 3.0) + 1.0})
    groups, _ = judge_all(find_runs([blocked]))
    c2 = next(res for res in groups[0].results if res.claim.key == "C2")
    assert c2.verdict == CONTRADICTED
    assert [v for _, _, v in c2.parts] == [SUPPORTED] * 4 + [CONTRADICTED]


def test_part_and_claim_verdicts_at_the_boundaries():
    def e(value, low, high):
        return Estimate(value, low, high, 3, 30)

    assert part_verdict("lower", e(-1.0, -2.0, -0.1)) == SUPPORTED
    assert part_verdict("lower", e(0.5, 0.0, 1.0)) == CONTRADICTED  # equality is where "lower" fails
    assert part_verdict("lower", e(0.0, -1.0, 1.0)) == INCONCLUSIVE
    assert part_verdict("higher", e(1.0, 0.1, 2.0)) == SUPPORTED
    assert part_verdict("higher", e(0.0, 0.0, 0.0)) == CONTRADICTED
    assert part_verdict("higher", e(1.0, -0.1, 2.0)) == INCONCLUSIVE
    assert part_verdict("zero", e(0.0, 0.0, 0.0)) == SUPPORTED
    assert part_verdict("zero", e(3.3, 0.0, 10.0)) == INCONCLUSIVE
    assert part_verdict("zero", e(30.0, 10.0, 50.0)) == CONTRADICTED
    assert part_verdict("lower", Estimate(-1.0, reason="no episode data")) == INCONCLUSIVE
    with pytest.raises(ValueError):
        part_verdict("sideways", e(0.0, 0.0, 0.0))
    assert claim_verdict([SUPPORTED, SUPPORTED]) == SUPPORTED
    assert claim_verdict([SUPPORTED, INCONCLUSIVE]) == INCONCLUSIVE
    assert claim_verdict([INCONCLUSIVE, CONTRADICTED, SUPPORTED]) == CONTRADICTED


def test_no_run_writes_nothing_and_fails(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty")]) == 1
    assert "nothing written: no run with a result" in capsys.readouterr().err
    assert list((tmp_path / "empty").iterdir()) == []


def test_a_metric_constant_over_every_episode_of_both_rows_is_not_testable_here(tmp_path, capsys):
    # The highway: ORR 0 in every episode of every row (before: "Stepwise Prediction has the lowest ORR" read
    # as contradicted, +0.00 [+0.00, +0.00]); UC the same constant in ForSim's and RIFT's episodes.
    sweep = tmp_path / "sweep"
    table_iii = {"stepwise": FORSIM_SIM, "constant_action": ("rift", "aligned", "constant_action"),
                 "single": ("rift", "aligned", "single"), "rift": RIFT_SIM, "il": ("il", "aligned", "stepwise")}
    for name, choices in table_iii.items():
        for seed in SEEDS:
            cpk = episodes(seed, 8.0, 3.0) - (2.0 if name == "stepwise" else 0.0)
            make_run_with_episodes(sweep / f"{name}_s{seed}", *choices, seed,
                                   {"ORR": np.zeros(N), "UC": np.full(N, 40.0), "CPK": cpk,
                                    "RP": episodes(seed + 10, 600.0, 200.0)})
    groups, _ = judge_all(find_runs([sweep]))
    results = {res.key: res for res in groups[0].results}
    c3 = results["C3"]
    assert c3.verdict == CONSTANT and [v for _, _, v in c3.parts] == [CONSTANT, CONSTANT]
    # C1: CPK lower (supported), RP not lower by more than 5 % (supported), UC constant: judged on the first two.
    c1 = results["C1"]
    assert [v for _, _, v in c1.parts] == [SUPPORTED, SUPPORTED, CONSTANT]
    assert c1.verdict == SUPPORTED
    assert c1.verdict_text == ("supported; not testable here (the metric is constant): "
                               "UC: ForSim-Pluto (ours) - RIFT-Pluto")
    assert claim_verdict([CONSTANT, INCONCLUSIVE]) == INCONCLUSIVE
    assert claim_verdict([CONSTANT, CONTRADICTED]) == CONTRADICTED
    assert claim_verdict([CONSTANT]) == CONSTANT
    assert main([str(sweep), "--out", str(tmp_path / "out")]) == 0
    written = capsys.readouterr().out
    line = next(x for x in written.splitlines() if x.startswith("| C1:"))
    assert "**supported**; not testable here (the metric is constant): UC: ForSim-Pluto (ours) - RIFT-Pluto |" in line
    assert "UC: ForSim-Pluto (ours) - RIFT-Pluto = +0.00 [+0.00, +0.00]: not testable here (the metric is constant)" \
        in line
    line = next(x for x in written.splitlines() if x.startswith("| C3:"))
    assert ("| **not testable here (the metric is constant)**: ORR: Stepwise Prediction - Constant-Action; ORR: "
            "Stepwise Prediction - Single-Prediction |") in line


def test_runs_of_different_configs_are_judged_apart(tmp_path):
    # -m experiment=rift,forsim algo.optimizer.lr=1e-4,3e-4: ForSim's CPK is RIFT's - 2 at lr=1e-4 and + 2 at
    # lr=3e-4 (pooled, the two would cancel): C1 is judged once per lr, on the runs of that lr alone.
    sweep = tmp_path / "sweep"
    for lr, delta in ((1e-4, -2.0), (3e-4, 2.0)):
        for seed in SEEDS:
            cpk, rp, uc = episodes(seed, 8.0, 3.0), episodes(seed + 10, 600.0, 200.0), episodes(seed + 20, 40.0, 10.0)
            config = {"algo": {"optimizer": {"lr": lr}}}
            make_run_with_episodes(sweep / f"rift_{lr}_s{seed}", *RIFT_SIM, seed, {"CPK": cpk, "RP": rp, "UC": uc},
                                   config=config)
            make_run_with_episodes(sweep / f"forsim_{lr}_s{seed}", *FORSIM_SIM, seed,
                                   {"CPK": cpk + delta, "RP": rp, "UC": uc - 1.0}, config=config)
    groups, _ = judge_all(find_runs([sweep]))
    results = {res.key: res for res in groups[0].results if res.claim.key == "C1"}
    assert sorted(results) == ["C1 [algo.optimizer.lr=0.0001]", "C1 [algo.optimizer.lr=0.0003]"]
    assert results["C1 [algo.optimizer.lr=0.0001]"].verdict == SUPPORTED
    assert results["C1 [algo.optimizer.lr=0.0003]"].verdict == CONTRADICTED
    assert results["C1 [algo.optimizer.lr=0.0003]"].parts[0][1].value == pytest.approx(2.0)
    assert results["C1 [algo.optimizer.lr=0.0003]"].parts[0][1].seeds == 3  # the seeds of one config, pooled
    # A key outside the rows' groups that no choice of one config per row shares: not testable, named.
    other = tmp_path / "other"
    for seed in SEEDS:
        make_run_with_episodes(other / f"rift_s{seed}", *RIFT_SIM, seed, {"CPK": episodes(seed, 8.0, 3.0)},
                               config={"model": {"horizon": 6}})
        make_run_with_episodes(other / f"forsim_s{seed}", *FORSIM_SIM, seed, {"CPK": episodes(seed, 6.0, 3.0)},
                               config={"model": {"horizon": 8}})
    groups, _ = judge_all(find_runs([other]))
    c1 = next(res for res in groups[0].results if res.claim.key == "C1")
    assert c1.verdict == ("not testable (no choice of one config per row agrees on the keys they share: "
                          "model.horizon: 6 / 8)")


def test_claims_of_a_run_folder_given_alone_are_not_written_into_it(tmp_path, capsys):
    run = tmp_path / "runs" / "rift_s0"
    make_run_with_episodes(run, *RIFT_SIM, 0, {"CPK": episodes(0, 8.0, 3.0)})
    before = sorted(p.name for p in run.iterdir())
    assert main([str(run)]) == 2
    assert f"nothing written: {run} (the default output folder" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == before
    assert main([str(run), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "claims.md").exists() and sorted(p.name for p in run.iterdir()) == before


def test_a_reference_row_added_to_a_table_is_not_part_of_the_lowest_among_claims(monkeypatch):
    import dataclasses

    import forsim.rows

    aligned = next(r for r in forsim.rows.ROWS if r.table == "II" and r.key == "aligned+stepwise")
    extra = dataclasses.replace(aligned, key="endpoint_aligned+stepwise", label="Endpoint-Aligned", reference=True)
    monkeypatch.setattr(forsim.rows, "ROWS", [*forsim.rows.ROWS, extra])
    from forsim.claims import _lowest

    others = {p.baseline.key for p in _lowest("II", "aligned+stepwise", "CPK")}
    assert extra.key not in others and len(others) == 4  # the paper's other four centre paradigms


def write_mix_run(folder, choices, seed, cpk, scenarios):
    """A finished ``env=mix`` run on ``world=torch`` (the tables label it ``mix@torch``): one evaluation episode per
    entry of ``cpk`` (its CPK, parts ``(cpk, 1 km)``), of the scenario at the same place of ``scenarios``;
    ``episode_metrics.csv`` with the scenario column, ``scenario_metrics.csv`` and ``metrics.csv``."""
    import pandas as pd

    from forsim.metrics import metric_keys

    from .test_tables import make_run, write_episodes

    make_run(folder, None, *choices, seed, world="torch", config={"env": {"name": "mix"}})
    write_episodes(folder, [100 * seed + k for k in range(len(cpk))], {"CPK": cpk})
    frame = pd.read_csv(folder / "episode_metrics.csv")
    frame.insert(2, "scenario", scenarios)
    frame.to_csv(folder / "episode_metrics.csv", index=False)
    identity = {"experiment": None, "algo": choices[0], "rollout": choices[1], "others": choices[2], "demos": "human",
                "env": "mix", "world": "torch", "budget": "small", "v_max": None, "seed": seed}
    by_scenario = frame.groupby("scenario", sort=False)[list(metric_keys())].mean().reset_index()
    pd.DataFrame([{**frame[list(metric_keys())].mean().to_dict(), **identity}]).to_csv(folder / "metrics.csv",
                                                                                        index=False)
    by_scenario.assign(**identity).to_csv(folder / "scenario_metrics.csv", index=False)


def test_the_tables_paired_view_of_a_mix_is_the_claims_difference(tmp_path):
    # A torch mix of two scenarios, two seeds of four paired episodes (highway, highway, roundabout, roundabout).
    # ForSim's CPK is RIFT's + 1 on the highway episodes and - 3 on the roundabout ones: over the whole mix
    # (what C1 judges) the paired difference is (1 + 1 - 3 - 3) / 4 = -1 in each seed, so -1; on the highway
    # alone +1. The tables used to sort "mix/highway@torch" before "mix@torch" ("/" < "@"), so their first
    # paired view read +1 where claims.md reads -1 for the same comparison.
    sweep, scenarios = tmp_path / "sweep", ["highway", "highway", "roundabout", "roundabout"]
    for seed in (0, 1):
        rift = np.array([2.0, 4.0, 6.0, 8.0]) + seed
        write_mix_run(sweep / f"rift_s{seed}", RIFT_SIM, seed, rift, scenarios)
        write_mix_run(sweep / f"forsim_s{seed}", FORSIM_SIM, seed, rift + [1.0, 1.0, -3.0, -3.0], scenarios)

    from forsim.claims import make_claims
    from forsim.metrics import metric_keys
    from forsim.tables import make_tables

    report = make_tables([sweep], out=tmp_path / "tables", figures=False, curves=False, tables=["I"])
    assert [v.result.env for v in report.views] == ["mix@torch", "mix/highway@torch", "mix/roundabout@torch"]
    table = {v.result.env: v.cells["forsim"]["CPK"] for v in report.views}
    assert table["mix@torch"].value == pytest.approx(-1.0) and table["mix/highway@torch"].value == pytest.approx(1.0)
    assert table["mix/roundabout@torch"].value == pytest.approx(-3.0)

    _, groups, _ = make_claims([sweep], out=tmp_path / "claims")
    [group] = groups
    c1 = next(res for res in group.results if res.claim.key == "C1")
    claimed = next(e for part, e, _ in c1.parts if part.metric == "CPK")
    assert group.env == "mix@torch" and claimed == table["mix@torch"]  # one function, one statistic
    assert claimed.low < -1.0 < claimed.high and claimed.episodes == 8

    # As written: tables.md's first paired view (the whole mix) shows claims.md's number and interval.
    first_view = report.markdown.split("### Paired differences vs RIFT-Pluto")[1]
    assert "(env=mix@torch, budget=small; seeds 0, 1)" in first_view.splitlines()[0]
    row = next(x for x in first_view.splitlines() if x.startswith("| ForSim-Pluto (ours) |"))
    cell = row.strip("|").split("|")[1 + metric_keys().index("CPK")].strip()
    assert cell.startswith("-1.00 [")
    claims_md = (tmp_path / "claims" / "claims.md").read_text()
    assert f"CPK: ForSim-Pluto (ours) - RIFT-Pluto = {cell.rstrip('*')}: " in claims_md
