"""Statistics over seeds with known answers: t quantiles, intervals, the paired test, per-seed gap
shares, the fraction picked on the validation split, and how the tables print them."""

from __future__ import annotations

import math

import pytest

from vrkit.report import default_pairs, plot_series
from vrkit.report.stats import holm, paired_test, summarize, t_cdf, t_quantile
from vrkit.report.tables import (
    compare_methods,
    make_rows,
    markdown_table,
    mean_gaps,
    select_fractions,
    total_gaps,
    summarize_rows,
    with_val_choice,
)


@pytest.mark.parametrize("df, q", [(1, 12.706205), (2, 4.302653), (4, 2.776445), (10, 2.228139), (30, 2.042272)])
def test_t_quantiles_match_the_tables(df, q):
    assert t_quantile(0.975, df) == pytest.approx(q, abs=1e-5)


def test_t_cdf_matches_the_closed_form_for_two_degrees_of_freedom():
    for t in (-3.0, -0.4, 0.0, 1.1, 7.5):
        assert t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(2 + t * t)), abs=1e-12)


def test_summary_of_three_seeds():
    s = summarize([0.30, 0.32, 0.34])
    assert s["n"] == 3 and s["mean"] == pytest.approx(0.32) and s["std"] == pytest.approx(0.02)
    half = 4.302653 * 0.02 / math.sqrt(3)
    assert s["half_width"] == pytest.approx(half, rel=1e-6)
    assert (s["ci_low"], s["ci_high"]) == pytest.approx((0.32 - half, 0.32 + half), rel=1e-6)


def test_one_seed_has_a_mean_and_no_interval():
    s = summarize([0.5])
    assert s["mean"] == 0.5 and s["std"] is None and s["ci_low"] is None
    assert summarize([])["mean"] is None


def test_paired_test_verdicts():
    # differences 0.10, 0.05, 0.02: mean 0.0567, sd 0.0404, t = 2.43 with 2 df -> p = 1 - t / sqrt(2 + t^2)
    weak = paired_test([0.30, 0.35, 0.33], [0.20, 0.30, 0.31])
    t = weak["t"]
    assert t == pytest.approx(0.17 / 3 / (math.sqrt(((0.10 - 0.17 / 3) ** 2 + (0.05 - 0.17 / 3) ** 2 + (0.02 - 0.17 / 3) ** 2) / 2) / math.sqrt(3)))
    assert weak["p"] == pytest.approx(1 - t / math.sqrt(2 + t * t), abs=1e-9) and not weak["significant"]
    # differences 0.10, 0.11, 0.09: t = 17.3, p = 0.0033
    strong = paired_test([0.40, 0.41, 0.39], [0.30, 0.30, 0.30])
    assert strong["p"] == pytest.approx(0.00332, abs=2e-5) and strong["significant"]
    assert strong["ci_low"] > 0
    # the same difference on every seed: no spread, significant; none at all: not
    assert paired_test([0.4, 0.5], [0.3, 0.4])["significant"]
    assert not paired_test([0.4, 0.5], [0.4, 0.5])["significant"]
    # one pair concludes nothing
    assert paired_test([0.9], [0.1])["p"] is None and not paired_test([0.9], [0.1])["significant"]
    with pytest.raises(ValueError):
        paired_test([0.1, 0.2], [0.1])


def _info(exp, kind, rig, seed, fraction=None, split="test"):
    return {"experiment": exp, "kind": kind, "rig": rig, "deltas": {}, "fraction": fraction, "seed": seed, "split": split}


def _study():
    """Three seeds, one target: source, oracle and an NVS experiment with fractions 0.25 and 1.0."""
    evals = []
    source = {0: 0.10, 1: 0.20, 2: 0.15}
    oracle = {0: 0.30, 1: 0.30, 2: 0.35}
    nvs = {0.25: {0: 0.20, 1: 0.25, 2: 0.25}, 1.0: {0: 0.28, 1: 0.27, 2: 0.33}}
    val = {0.25: 0.40, 1.0: 0.30}  # the validation split prefers 0.25, the test split 1.0
    for seed in (0, 1, 2):
        evals.append((_info("source", "source", "t", seed), {"iou": source[seed]}))
        evals.append((_info("oracle", "oracle", "t", seed), {"iou": oracle[seed]}))
        for f in (0.25, 1.0):
            evals.append((_info("nvs", "nvs", "t", seed, f), {"iou": nvs[f][seed]}))
            evals.append((_info("nvs", "nvs", "t", seed, f, "val"), {"iou": val[f] + 0.01 * seed}))
    return make_rows(evals, ["source", "t"]), source, oracle, nvs


def test_gap_is_computed_per_seed_then_summarised():
    rows, source, oracle, nvs = _study()
    summary = {(r["method"], r["rig"]): r for r in summarize_rows(rows)}
    per_seed = [(nvs[1.0][s] - source[s]) / (oracle[s] - source[s]) for s in (0, 1, 2)]
    cell = summary[("nvs@1", "t")]
    assert cell["gap_recovered"] == pytest.approx(sum(per_seed) / 3)
    ratio_of_means = (sum(nvs[1.0].values()) - sum(source.values())) / (sum(oracle.values()) - sum(source.values()))
    assert cell["gap_recovered"] != pytest.approx(ratio_of_means)
    assert cell["n"] == 3 and cell["seeds"] == "0 1 2"
    assert cell["iou_ci_low"] < cell["iou"] < cell["iou_ci_high"]
    gaps = mean_gaps(rows, ["t"])
    assert gaps["nvs@1"]["mean"] == pytest.approx(sum(per_seed) / 3) and gaps["nvs@1"]["targets"] == 1


def test_total_gap_weighs_each_target_by_its_gap():
    # Two targets, two seeds. Target "a" has a gap of 0.20, "b" of 0.02 (just above MIN_GAP): the
    # mean of the shares is pulled around by "b", the share of the summed gap is not.
    iou = {  # seed: {(kind, rig): IoU}
        0: {("source", "a"): 0.10, ("oracle", "a"): 0.30, ("nvs", "a"): 0.26,
            ("source", "b"): 0.30, ("oracle", "b"): 0.32, ("nvs", "b"): 0.27},
        1: {("source", "a"): 0.12, ("oracle", "a"): 0.32, ("nvs", "a"): 0.28,
            ("source", "b"): 0.30, ("oracle", "b"): 0.32, ("nvs", "b"): 0.33},
    }
    evals = [(_info(kind, kind, rig, seed), {"iou": v}) for seed, cells in iou.items() for (kind, rig), v in cells.items()]
    rows = make_rows(evals, ["a", "b"])
    total, mean = total_gaps(rows, ["a", "b"])["nvs"], mean_gaps(rows, ["a", "b"])["nvs"]
    # seed 0: (0.16 - 0.03) / (0.20 + 0.02) = 0.5909; seed 1: (0.16 + 0.03) / 0.22 = 0.8636
    assert total["per_seed"] == pytest.approx({0: 0.13 / 0.22, 1: 0.19 / 0.22})
    assert total["targets"] == 2 and total["mean"] == pytest.approx(0.16 / 0.22)
    s = summarize([0.13 / 0.22, 0.19 / 0.22])
    assert (total["ci_low"], total["ci_high"]) == pytest.approx((s["ci_low"], s["ci_high"]))
    # per-target shares: seed 0 (0.8 - 1.5) / 2 = -0.35, seed 1 (0.8 + 1.5) / 2 = 1.15
    assert mean["per_seed"] == pytest.approx({0: -0.35, 1: 1.15})
    # The mean gap covers the same targets on every seed: where one seed has no gap ("b" within
    # MIN_GAP of its source), "b" leaves every seed's mean, not just that seed's.
    no_gap = [{**r, "iou": 0.305} if (r["seed"], r["kind"], r["rig"]) == (1, "oracle", "b") else r for r in rows]
    narrowed = mean_gaps(make_rows([(_info(r["kind"], r["kind"], r["rig"], r["seed"]), {"iou": r["iou"]}) for r in no_gap], ["a", "b"]), ["a", "b"])
    assert narrowed["nvs"]["targets"] == 1 and narrowed["nvs"]["per_seed"] == pytest.approx({0: 0.8, 1: 0.8})
    # ... and so does the total gap: without seed 1's oracle on "b", "b" leaves both seeds' totals.
    no_oracle = [r for r in rows if (r["seed"], r["kind"], r["rig"]) != (1, "oracle", "b")]
    assert total_gaps(no_oracle, ["a", "b"])["nvs"]["per_seed"] == pytest.approx({0: 0.8, 1: 0.8})
    # a seed missing the method on one target does not count
    partial = [r for r in rows if not (r["seed"] == 1 and r["kind"] == "nvs" and r["rig"] == "b")]
    assert total_gaps(partial, ["a", "b"])["nvs"]["per_seed"] == pytest.approx({0: 0.13 / 0.22})
    table = markdown_table(summarize_rows(rows), ["source", "a", "b"], mean_gap=mean_gaps(rows, ["a", "b"]),
                           total_gap=total_gaps(rows, ["a", "b"]))
    assert table.splitlines()[0].endswith("| mean gap | total gap |")
    assert table.splitlines()[3].startswith("| nvs |") and table.splitlines()[3].endswith(f"| 40% ± 953% | 73% ± 173% |")


def test_the_fraction_is_picked_on_the_validation_split_never_on_test():
    rows, *_ = _study()
    choice = select_fractions(rows)
    assert choice == {("nvs", "t"): 0.25}  # test IoU would have picked 1.0
    full = with_val_choice(rows, choice)
    picked = sorted(r["iou"] for r in full if r["method"] == "nvs@val")
    assert picked == sorted([0.20, 0.25, 0.25])
    assert all(r["split"] == "test" for r in full if r["method"] == "nvs@val")


def test_comparisons_pair_seeds_and_the_table_prints_intervals():
    rows, *_ = _study()
    summary = summarize_rows(rows)
    tests = {(c["a"], c["b"], c["rig"]): c for c in compare_methods(rows, [("nvs@1", "source"), ("nvs@1", "nvs@0.25")])}
    c = tests[("nvs@1", "source", "t")]
    assert c["n"] == 3 and c["mean_diff"] == pytest.approx((0.18 + 0.07 + 0.18) / 3)
    # differences 0.18, 0.07, 0.18: t = 3.91, p = 0.060, so not significant at 5% with three seeds
    assert c["p"] == pytest.approx(1 - c["t"] / math.sqrt(2 + c["t"] ** 2)) and 0.05 < c["p"] < 0.07
    assert not c["significant"]
    assert ("source", "nvs@1") in {(b, a) for a, b in default_pairs(summary)}
    table = markdown_table(summary, ["source", "t"], mean_gap=mean_gaps(rows, ["t"]))
    s = summarize([0.10, 0.20, 0.15])
    assert f"| source | {s['mean']:.3f} ± {s['half_width']:.3f} |" in table
    assert table.splitlines()[0].endswith("| mean gap |")
    # plot points carry the interval's half-width as an error bar
    series = plot_series([{**r, "yaw": 0, "pitch": 2.0 if r["rig"] == "t" else 0, "roll": 0, "height": 0, "depth": 0,
                           "lateral": 0} for r in summary], "pitch")
    x, y, half = next(p for p in series["source"] if p[0] == 2.0)
    assert y == pytest.approx(0.15) and half == pytest.approx(s["half_width"])


def test_holm_adjusts_known_p_values():
    # sorted 0.005, 0.01, 0.03, 0.04 of m = 4: 4 * 0.005, 3 * 0.01, max(2 * 0.03, .), max(1 * 0.04, 0.06)
    assert holm([0.01, 0.04, 0.03, 0.005, None]) == pytest.approx([0.03, 0.06, 0.06, 0.02, None])
    assert holm([0.5, 0.9]) == [1.0, 1.0]  # capped at 1
    assert holm([0.02]) == [0.02] and holm([None, None]) == [None, None] and holm([]) == []
    # never below the raw p-value, never above Bonferroni's m * p
    ps = [0.001, 0.2, 0.013, 0.04, 0.0301, 0.7]
    for p, adjusted in zip(ps, holm(ps)):
        assert p <= adjusted <= min(1.0, len(ps) * p)


def test_the_report_adjusts_every_paired_test_it_runs():
    from types import SimpleNamespace

    from vrkit.report import _comparison_table, summarize_study

    rows, *_ = _study()
    # two more methods on the target and a second target, so that the report runs several tests
    more = [(_info(exp, kind, rig, seed), {"iou": iou + 0.01 * seed * (1 if exp == "aug" else -1)})
            for seed in (0, 1, 2) for exp, kind, rig, iou in
            (("aug", "extrinsic_aug", "t", 0.16), ("star", "source_star", "t", 0.14), ("source", "source", "u", 0.1),
             ("oracle", "oracle", "u", 0.3), ("aug", "extrinsic_aug", "u", 0.2), ("star", "source_star", "u", 0.12))]
    rows = make_rows([*[({**{k: r[k] for k in ("experiment", "kind", "rig", "fraction", "seed", "split")}, "deltas": {}},
                         {"iou": r["iou"]}) for r in rows], *more], ["source", "t", "u"])
    study = summarize_study(SimpleNamespace(target_names=["t", "u"], experiments=(), seeds=(0, 1, 2)), rows)
    tested = [c for c in study["comparisons"] if c["p"] is not None]
    assert len(tested) >= 5
    assert [c["p_holm"] for c in tested] == pytest.approx(holm([c["p"] for c in tested]))
    # nvs@val beats source on every seed (0.10, 0.05, 0.10): p < 0.05 alone, but not over all the tests
    c = next(c for c in tested if (c["a"], c["b"], c["rig"]) == ("nvs@val", "source", "t"))
    assert c["significant"] and c["p"] < 0.05 and not c["significant_holm"] and c["p_holm"] > 0.05
    table = _comparison_table(study["comparisons"])
    assert f"| p, Holm over {len(tested)} tests | significant after Holm |" in table.splitlines()[0]
    assert f"| {c['p']:.3f} | yes | {c['p_holm']:.3f} | no |" in table


def test_no_fraction_is_picked_before_every_fraction_is_evaluated_on_every_seed():
    rows, *_ = _study()  # fractions 0.25 and 1.0, seeds 0-2: the validation split prefers 0.25
    assert select_fractions(rows, {"nvs": [0.25, 1.0]}, [0, 1, 2]) == {("nvs", "t"): 0.25}
    # the recipe sweeps a third fraction, not evaluated yet: no pick among the two finished
    assert select_fractions(rows, {"nvs": [0.25, 0.5, 1.0]}, [0, 1, 2]) == {}
    # or runs a seed whose validation rows are not in yet
    assert select_fractions(rows, {"nvs": [0.25, 1.0]}, [0, 1, 2, 3]) == {}
    unfinished = [r for r in rows if not (r["split"] == "val" and r["fraction"] == 1.0 and r["seed"] == 2)]
    assert select_fractions(unfinished, {"nvs": [0.25, 1.0]}, [0, 1, 2]) == {}
