"""The paper's tables as data, the comparison markdown and the headline conclusions (recipes.paper)."""

import copy
import math

import pytest

from recipes.paper import (
    COMPONENT_METRICS,
    METRICS,
    conclusions_table,
    headline_conclusions,
    load_paper_tables,
    paper_comparison,
    seed_results,
    with_range,
)

TABLE_I_METRICS = {"position_rmse", "mae_x", "mae_y", "sigma_x", "sigma_y"}


@pytest.fixture
def paper():
    """The paper's numbers in the study's shape; a fresh copy, so a test may change it."""
    return copy.deepcopy(load_paper_tables()["results"])


def _rows(markdown: str, table: str) -> dict[str, list[str]]:
    """The rows of one ``### Table <number>:`` section, by their first cell."""
    rows, inside = {}, False
    for line in markdown.splitlines():
        if line.startswith("### "):
            inside = line.startswith(f"### Table {table}:")
        elif inside and line.startswith("| ") and not line.startswith("| metric"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def test_the_tables_hold_the_papers_numbers():
    tables = load_paper_tables()
    results = tables["results"]
    assert results["IMM"]["eight"]["position_rmse"] == 1.08
    assert results["KalmanNet"]["follow"]["velocity_rmse"] == 1.59
    assert results["KalmanNet"]["validation"]["position_rmse"] == 1.13
    assert results["KalmanNet"]["eight"]["acceleration_rmse"] == 17.96
    assert results["IMM"]["eight"]["mae_x"] == 0.655
    assert results["KalmanNet"]["eight"]["mae_ax"] == 9.90
    assert results["IMM"]["follow"]["sigma_ay"] == 2.25
    assert results["KalmanNet"]["validation"]["sigma_y"] == 0.81
    assert tables["source"].startswith("Mehrfard, Duraisamy, Haag, Geiss (2024)")
    assert "Tables I-III" in tables["source"]
    assert {n: t["split"] for n, t in tables["tables"].items()} == {"I": "validation", "II": "eight", "III": "follow"}


def test_every_metric_of_the_papers_tables_is_present():
    results = load_paper_tables()["results"]
    # Table I: KalmanNet only, position only.
    assert set(results["KalmanNet"]["validation"]) == TABLE_I_METRICS
    assert "validation" not in results["IMM"]
    # Tables II and III: both filters, RMSE of three quantities, MAE and σ of six components.
    for scene in ("eight", "follow"):
        for name in ("KalmanNet", "IMM"):
            numbers = results[name][scene]
            assert set(numbers) == set(METRICS) and len(METRICS) == 15
            assert all(isinstance(v, float) and v > 0 for v in numbers.values())


def test_the_papers_own_numbers_agree_with_every_claim(paper):
    conclusions = headline_conclusions(paper)
    assert len(conclusions) == 9
    assert [c["agrees"] for c in conclusions] == [True] * 9
    assert all(set(c) == {"claim", "paper", "study", "agrees", "verdict"} for c in conclusions)
    assert {c["verdict"] for c in conclusions} == {"agrees"}
    assert conclusions[0]["paper"] == "IMM 1.08 < KalmanNet 1.23"
    assert conclusions[4]["paper"] == "IMM 0.45 < KalmanNet 1.59"
    # The paper's "almost every": counted from its tables (σ y ties on eight, y loses twice on follow).
    assert conclusions[7]["paper"] == "IMM lower on 11 of 12 MAE/σ components"
    assert conclusions[8]["paper"] == "IMM lower on 10 of 12 MAE/σ components"


def test_swapping_kalmannet_and_imm_flips_the_rmse_claims(paper):
    swapped = {"KalmanNet": paper["IMM"], "IMM": paper["KalmanNet"]}
    conclusions = headline_conclusions(swapped)
    assert [c["agrees"] for c in conclusions[:6]] == [False] * 6
    assert conclusions[0]["study"] == "IMM 1.23 > KalmanNet 1.08"
    # Follow easier than eight holds for both filters whichever name each carries.
    assert conclusions[6]["agrees"] is True
    assert conclusions[7]["study"] == "IMM lower on 0 of 12 MAE/σ components"
    assert [c["agrees"] for c in conclusions[7:]] == [False, False]
    assert conclusions_table(conclusions).count("| disagrees |") == 8


def test_a_half_of_the_components_is_enough_for_almost_every(paper):
    # On follow the paper's IMM wins 10 of 12; let KalmanNet win four more -> 6 of 12, still holds.
    for metric in ("mae_vx", "mae_vy", "sigma_vx", "sigma_vy"):
        paper["KalmanNet"]["follow"][metric] = 0.01
    assert headline_conclusions(paper)[8]["agrees"] is True
    paper["KalmanNet"]["follow"]["mae_ax"] = 0.01  # 5 of 12: no longer
    last = headline_conclusions(paper)[8]
    assert last["study"] == "IMM lower on 5 of 12 MAE/σ components" and last["agrees"] is False


def test_missing_numbers_give_none_and_a_dash(paper):
    conclusions = headline_conclusions({})
    assert [c["agrees"] for c in conclusions] == [None] * 9
    assert conclusions[0]["study"] == "IMM – vs KalmanNet –"
    assert all(line.endswith("| – |") for line in conclusions_table(conclusions).splitlines()[2:])
    markdown = paper_comparison({})
    for table in ("I", "II", "III"):
        assert all(cells[1] == "–" and cells[3] == "–" for cells in _rows(markdown, table).values())

    del paper["IMM"]["eight"]["sigma_ay"]
    paper["KalmanNet"]["follow"]["position_rmse"] = None
    paper["IMM"]["follow"]["velocity_rmse"] = math.nan
    conclusions = headline_conclusions(paper)
    assert [c["agrees"] for c in conclusions] == [True, True, True, None, None, True, None, None, True]
    assert conclusions[7]["study"] == "IMM lower on 10 of 11 MAE/σ components (1 unknown)"
    rows = _rows(paper_comparison(paper), "II")
    assert rows["σ ay (m/s²)"] == ["8.37", "8.37", "7.60", "–"]
    assert _rows(paper_comparison(paper), "III")["RMSE velocity (m/s)"] == ["1.59", "1.59", "0.45", "–"]


def test_the_markdown_puts_each_number_in_its_row_and_column():
    study = {
        "KalmanNet": {"validation": {"mae_y": 0.123456}, "eight": {"velocity_rmse": 3.14159}},
        "IMM": {"validation": {"mae_y": 0.5}, "eight": {"velocity_rmse": 2.71828}, "follow": {"sigma_ax": 42.0}},
        "IMM (tuned)": {"eight": {"velocity_rmse": 99.0}},
    }
    markdown = paper_comparison(study)
    assert markdown.startswith("Paper: Mehrfard, Duraisamy, Haag, Geiss (2024)")
    assert "| metric | paper KalmanNet | study KalmanNet | paper IMM | study IMM |" in markdown
    table_i, table_ii, table_iii = (_rows(markdown, t) for t in ("I", "II", "III"))
    # Table I has the paper's five metrics only; the paper has no IMM there, the study may.
    assert list(table_i) == ["RMSE position (m)", "MAE x (m)", "MAE y (m)", "σ x (m)", "σ y (m)"]
    assert table_i["MAE y (m)"] == ["0.65", "0.1235", "–", "0.5"]
    assert table_ii["RMSE velocity (m/s)"] == ["2.98", "3.142", "1.28", "2.718"]
    assert table_iii["RMSE velocity (m/s)"] == ["1.59", "–", "0.45", "–"]
    assert table_iii["σ ax (m/s²)"] == ["6.80", "–", "3.53", "42"]
    # The paper's numbers as printed: trailing zeros kept, its one three-decimal number whole.
    assert table_ii["MAE ax (m/s²)"][0] == "9.90" and table_ii["MAE x (m)"][2] == "0.655"
    assert len(table_ii) == len(table_iii) == 15
    assert "99" not in markdown  # estimators other than the paper's two are not read


def test_scenes_map_the_papers_scenes_to_the_studys_splits(paper):
    study = {"KalmanNet": {"eight_continuous": paper["KalmanNet"]["eight"], "eight": {"position_rmse": 0.1}},
             "IMM": {"eight_continuous": paper["IMM"]["eight"], "eight": {"position_rmse": 5.0}}}
    scenes = {"eight": "eight_continuous"}
    markdown = paper_comparison(study, scenes)
    assert "### Table II: eight drive (the study's split `eight_continuous`)" in markdown
    assert "### Table III: follow drive (the study's split `follow`)" in markdown
    assert _rows(markdown, "II")["RMSE position (m)"] == ["1.23", "1.23", "1.08", "1.08"]
    conclusions = headline_conclusions(study, scenes)
    assert [c["agrees"] for c in conclusions[:3]] == [True] * 3
    assert headline_conclusions(study)[0]["agrees"] is False  # the default reads the split "eight"
    with pytest.raises(ValueError, match="eigth"):
        paper_comparison(study, {"eigth": "eight_continuous"})
    held_out = {"KalmanNet": {"validation_centroid": paper["KalmanNet"]["validation"]}}
    markdown = paper_comparison(held_out, {"validation": "validation_centroid"})
    assert "(the study's split `validation_centroid`)" in markdown
    assert _rows(markdown, "I")["RMSE position (m)"][:2] == ["1.13", "1.13"]


def test_the_component_claims_count_the_twelve_mae_and_sigma_components():
    assert COMPONENT_METRICS == tuple(f"{kind}_{c}" for kind in ("mae", "sigma") for c in ("x", "y", "vx", "vy", "ax", "ay"))


def test_a_tie_is_not_lower(paper):
    paper["IMM"]["eight"]["position_rmse"] = paper["KalmanNet"]["eight"]["position_rmse"]
    first = headline_conclusions(paper)[0]
    assert first["study"] == "IMM 1.23 = KalmanNet 1.23" and first["agrees"] is False


def _seeds(paper: dict, per_seed: dict[tuple[str, str, str], list[float]]) -> dict:
    """The paper's numbers as a study of several seeds: each metric's value on every seed
    (``per_seed`` where given, else the paper's number on each), the mean beside them."""
    n = len(next(iter(per_seed.values())))
    results = copy.deepcopy(paper)
    for name, splits in results.items():
        for split, metrics in splits.items():
            for metric in list(metrics):
                values = per_seed.get((name, split, metric), [metrics[metric]] * n)
                metrics[metric] = None if None in values else sum(values) / n
                metrics[f"{metric}_per_seed"] = values
    return results


def test_a_claim_the_seeds_disagree_on_is_not_resolved(paper):
    """The study agrees or disagrees with a claim only where every seed does: made-up seeds
    where the IMM's eight position RMSE is below KalmanNet's (1.23) on two seeds and above it
    on the third leave that claim unresolved, even though the mean (1.2) is below."""
    results = _seeds(paper, {("IMM", "eight", "position_rmse"): [1.0, 1.1, 1.5]})
    first = headline_conclusions(results)[0]
    assert first["verdict"] == "not resolved" and first["agrees"] is None
    assert first["study"] == "IMM 1.2 < KalmanNet 1.23; holds on 2 of 3 seeds"
    assert "| eight: the IMM's position RMSE is lower than KalmanNet's | IMM 1.08 < KalmanNet 1.23 | IMM 1.2 < KalmanNet " \
           "1.23; holds on 2 of 3 seeds | not resolved |" in conclusions_table(headline_conclusions(results))
    # Every other claim: the paper's numbers on every seed, so every seed agrees.
    assert [c["verdict"] for c in headline_conclusions(results)[1:]] == ["agrees"] * 8
    # Every seed on the other side: the study disagrees, resolved.
    results = _seeds(paper, {("IMM", "eight", "position_rmse"): [1.3, 1.4, 1.5]})
    first = headline_conclusions(results)[0]
    assert first["verdict"] == "disagrees" and first["agrees"] is False
    assert first["study"].endswith("holds on 0 of 3 seeds")
    # The mean alone would say "agrees" here (1.2 < 1.23): the seeds (one at 1.5) do not.
    results = _seeds(paper, {("IMM", "eight", "position_rmse"): [1.05, 1.05, 1.5],
                             ("KalmanNet", "eight", "position_rmse"): [1.23, 1.23, 1.23]})
    assert headline_conclusions(results)[0]["verdict"] == "not resolved"
    # A seed without the number: unknown, not a verdict.
    results = _seeds(paper, {("IMM", "eight", "position_rmse"): [1.0, None, 1.0]})
    assert headline_conclusions(results)[0]["verdict"] == "–"


def test_the_component_count_is_judged_on_every_seed(paper):
    # Follow: the paper's IMM wins 10 of 12. On one seed KalmanNet wins five more: 5 of 12 there.
    per_seed = {("KalmanNet", "follow", m): [paper["KalmanNet"]["follow"][m], 0.01]
                for m in ("mae_vx", "mae_vy", "sigma_vx", "sigma_vy", "mae_ax")}
    last = headline_conclusions(_seeds(paper, per_seed))[8]
    assert last["verdict"] == "not resolved" and last["study"].endswith("holds on 1 of 2 seeds")


def test_the_studys_numbers_print_with_their_range_over_seeds(paper):
    results = _seeds(paper, {("IMM", "eight", "position_rmse"): [1.0, 1.1, 1.5]})
    rows = _rows(paper_comparison(results), "II")
    assert rows["RMSE position (m)"] == ["1.23", "1.23 [1.23, 1.23]", "1.08", "1.2 [1, 1.5]"]
    assert with_range(2.0, [1.0, 3.0]) == "2 [1, 3]" and with_range(2.0, [2.0]) == "2"
    assert with_range(None, [1.0, 3.0]) == "–" and with_range(2.0, [1.0, None]) == "2"
    assert seed_results(results, 2)["IMM"]["eight"]["position_rmse"] == 1.5
    assert "position_rmse_per_seed" not in seed_results(results, 2)["IMM"]["eight"]
