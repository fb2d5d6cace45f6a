"""The paper's Tables I-III next to the study's numbers, and the paper's headline conclusions checked.

Mehrfard et al. (2024) print KalmanNet's numbers on a held-out split of its training data
(Table I) and KalmanNet against an untuned IMM on an ``eight`` and a ``follow`` drive (Tables II
and III). ``paper_tables.json`` beside this module holds them in the study's own shape,
``results[estimator][split][metric]`` with the study's metric names, so the paper's numbers and
the study's go through the same code and a claim checked on one side is checked on the other
in exactly the same way.

The study runs several seeds: its ``results[estimator][split][metric]`` is the mean over them
and ``<metric>_per_seed`` beside it each seed's value. Its numbers print as the mean with the
range ``[min, max]`` over seeds, and a claim is judged on every seed: the study "agrees" or
"disagrees" with the paper only where every seed gives the same verdict, else the claim is
"not resolved".

This module needs neither torch nor matplotlib: it only reads numbers.

Example:
    >>> from recipes.paper import headline_conclusions, load_paper_tables
    >>> paper = load_paper_tables()["results"]
    >>> all(c["agrees"] for c in headline_conclusions(paper))
    True
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable, NamedTuple

TABLES_FILE = Path(__file__).with_name("paper_tables.json")
PAIR = ("KalmanNet", "IMM")
HELD_OUT = "validation"
DEFAULT_SCENES = {"eight": "eight", "follow": "follow"}
# The paper's state components, in its order; the same as estimators.keys.STATE_NAMES, spelled out
# here so that reading the paper's tables does not import torch.
COMPONENTS = ("x", "y", "vx", "vy", "ax", "ay")
QUANTITIES = ("position", "velocity", "acceleration")
UNITS = {"position": "m", "velocity": "m/s", "acceleration": "m/s²"}
COMPONENT_QUANTITY = {"x": "position", "y": "position", "vx": "velocity", "vy": "velocity",
                      "ax": "acceleration", "ay": "acceleration"}
# Every metric the paper's tables can hold, in the order the rows are printed.
METRICS = (*(f"{q}_rmse" for q in QUANTITIES), *(f"mae_{c}" for c in COMPONENTS),
           *(f"sigma_{c}" for c in COMPONENTS))
COMPONENT_METRICS = METRICS[len(QUANTITIES):]
PER_SEED = "_per_seed"  # results[estimator][split][metric + PER_SEED]: the metric's value on each seed


def load_paper_tables() -> dict:
    """The paper's Tables I-III, as stored in ``paper_tables.json`` beside this module.

    Returns:
        A dict with ``source`` (the citation), ``tables`` (table number -> the paper's split,
        title and estimators), ``results`` (``results[estimator][split][metric]``, the paper's
        numbers in the study's shape), ``consistency_in_text`` (what the paper says in words
        about NEES, NIS and covariance volume) and ``data`` (its data set sizes).

    Example:
        >>> tables = load_paper_tables()
        >>> tables["results"]["IMM"]["eight"]["position_rmse"]
        1.08
        >>> {number: table["split"] for number, table in tables["tables"].items()}
        {'I': 'validation', 'II': 'eight', 'III': 'follow'}
    """
    return json.loads(TABLES_FILE.read_text(encoding="utf-8"))


def four_digits(value: float | None) -> str:
    """A number of the report: four significant digits ("–" where it is missing)."""
    return "–" if value is None else f"{value:.4g}"


def _fmt_paper(value: float | None) -> str:
    # The paper prints two decimals ("9.90", "0.50"), more only where it needs them ("0.655");
    # JSON keeps neither trailing zero, so put them back to show the numbers as printed.
    if value is None:
        return "–"
    two_decimals = f"{value:.2f}"
    return two_decimals if float(two_decimals) == value else f"{value:.4g}"


def _number(value) -> float | None:
    if value is None:
        return None
    value = float(value)
    return None if math.isnan(value) else value


def _value(results: dict, estimator: str, split: str, metric: str) -> float | None:
    """One number of ``results``, None where it is absent or NaN (NaN compares as neither side)."""
    return _number(((results.get(estimator) or {}).get(split) or {}).get(metric))


def per_seed(results: dict, estimator: str, split: str, metric: str) -> list[float | None]:
    """The per-seed values of one metric (``<metric>_per_seed``; [] where there are none),
    None for a seed that lacks it."""
    values = ((results.get(estimator) or {}).get(split) or {}).get(metric + PER_SEED)
    return [_number(v) for v in values] if isinstance(values, (list, tuple)) else []


def seed_count(results: dict) -> int:
    """How many seeds ``results`` hold (the longest ``<metric>_per_seed`` list; 0: none)."""
    return max((len(v) for splits in results.values() if isinstance(splits, dict) for metrics in splits.values()
                if isinstance(metrics, dict) for k, v in metrics.items() if k.endswith(PER_SEED) and isinstance(v, list)),
               default=0)


def seed_results(results: dict, index: int) -> dict:
    """``results`` as the seed ``index`` alone gives them: every metric with per-seed values
    replaced by that seed's (None where it lacks one), the others as they are.

    Example:
        >>> seed_results({"IMM": {"eight": {"position_rmse": 1.5, "position_rmse_per_seed": [1.0, 2.0]}}}, 1)
        {'IMM': {'eight': {'position_rmse': 2.0}}}
    """
    out = {}
    for name, splits in results.items():
        out[name] = {}
        for split, metrics in (splits or {}).items():
            out[name][split] = {}
            for metric, value in (metrics or {}).items():
                if metric.endswith(PER_SEED):
                    continue
                values = metrics.get(metric + PER_SEED)
                if isinstance(values, (list, tuple)):
                    value = values[index] if index < len(values) else None
                out[name][split][metric] = value
    return out


def with_range(mean: float | None, values: list[float | None], fmt: Callable[[float | None], str] = None) -> str:
    """``mean`` printed with the range over seeds, ``"mean [min, max]"``, where there are two
    or more seeds and each has a value; else the mean alone ("–" where it is missing).

    Example:
        >>> with_range(1.5, [1.0, 2.0]), with_range(1.5, [1.5]), with_range(None, [1.0, None])
        ('1.5 [1, 2]', '1.5', '–')
    """
    fmt = fmt or four_digits
    if mean is None or len(values) < 2 or any(v is None for v in values):
        return fmt(mean)
    return f"{fmt(mean)} [{fmt(min(values))}, {fmt(max(values))}]"


def _study_splits(scenes: dict[str, str] | None) -> dict[str, str]:
    """The study's split name for each of the paper's splits (its held-out one and its scenes)."""
    unknown = set(scenes or {}) - set(DEFAULT_SCENES) - {HELD_OUT}
    if unknown:
        raise ValueError(f"scenes maps the paper's splits {sorted([HELD_OUT, *DEFAULT_SCENES])}, got {sorted(unknown)}")
    return {HELD_OUT: HELD_OUT, **DEFAULT_SCENES, **(scenes or {})}


class _Numbers(NamedTuple):
    """One side of the comparison: its results, its split per paper split, how it prints numbers."""

    results: dict
    splits: dict[str, str]
    fmt: Callable[[float | None], str]

    def value(self, estimator: str, paper_split: str, metric: str) -> float | None:
        return _value(self.results, estimator, self.splits[paper_split], metric)

    def cell(self, estimator: str, paper_split: str, metric: str) -> str:
        """The number as printed: with its range over seeds where the side has seeds."""
        split = self.splits[paper_split]
        return with_range(self.value(estimator, paper_split, metric), per_seed(self.results, estimator, split, metric),
                          self.fmt)

    def seeds(self) -> list["_Numbers"]:
        """This side as each of its seeds alone gives it ([] for a side without seeds)."""
        return [self._replace(results=seed_results(self.results, i)) for i in range(seed_count(self.results))]


def _label(metric: str) -> str:
    if metric.endswith("_rmse"):
        quantity = metric.removesuffix("_rmse")
        return f"RMSE {quantity} ({UNITS[quantity]})"
    kind, component = metric.split("_")
    return f"{'MAE' if kind == 'mae' else 'σ'} {component} ({UNITS[COMPONENT_QUANTITY[component]]})"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table (the report's too; this module imports no torch, so it lives here)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _comparison_table(paper: _Numbers, study: _Numbers, paper_split: str) -> str:
    # The rows are the metrics the paper printed for this split: Table I has no velocity or
    # acceleration, and a study number the paper lacks has nothing to be compared with here.
    printed = [m for m in METRICS if any(paper.value(name, paper_split, m) is not None for name in PAIR)]
    header = ["metric", *(f"{side} {name}" for name in PAIR for side in ("paper", "study"))]
    rows = [[_label(metric), *(side.cell(name, paper_split, metric) for name in PAIR for side in (paper, study))]
            for metric in printed]
    return markdown_table(header, rows)


def _sides(results: dict, scenes: dict[str, str] | None) -> tuple[_Numbers, _Numbers]:
    tables = load_paper_tables()
    paper_splits = {HELD_OUT: HELD_OUT, **{scene: scene for scene in DEFAULT_SCENES}}
    return _Numbers(tables["results"], paper_splits, _fmt_paper), _Numbers(results, _study_splits(scenes), four_digits)


def paper_comparison(results: dict, scenes: dict[str, str] | None = None) -> str:
    """Markdown of the paper's Tables I-III with the study's numbers beside the paper's.

    Args:
        results: the study's metrics, ``results[estimator][split][metric]``; only ``KalmanNet``
            and ``IMM`` are read. A number that is missing, None or NaN prints as "–".
        scenes: the study's split for each of the paper's splits, ``{"eight": ..., "follow": ...}``
            and optionally ``"validation"`` (the held-out one); a split left out keeps its own name.

    Returns:
        One ``### Table ...`` section per table, columns metric | paper KalmanNet | study
        KalmanNet | paper IMM | study IMM; the paper's numbers as printed, the study's to 4
        significant digits, with their range ``[min, max]`` over seeds where ``results``
        has ``<metric>_per_seed`` values of two or more seeds.

    Example:
        >>> study = {"KalmanNet": {"eight": {"position_rmse": 1.5}},
        ...          "IMM": {"eight": {"position_rmse": 0.987654}}}
        >>> table_ii = paper_comparison(study).split("### Table II")[1]
        >>> print(next(line for line in table_ii.splitlines() if line.startswith("| RMSE position")))
        | RMSE position (m) | 1.23 | 1.5 | 1.08 | 0.9877 |
    """
    paper, study = _sides(results, scenes)
    tables = load_paper_tables()
    lines = [f"Paper: {tables['source']}.", ""]
    for number, table in tables["tables"].items():
        split = table["split"]
        lines += [f"### Table {number}: {table['title']} (the study's split `{study.splits[split]}`)", "",
                  _comparison_table(paper, study, split), ""]
    return "\n".join(lines)


def _relation(a: float, b: float) -> str:
    return "<" if a < b else ">" if a > b else "="


def _imm_lower(numbers: _Numbers, scene: str, metric: str) -> tuple[bool | None, str]:
    imm, kalmannet = numbers.value("IMM", scene, metric), numbers.value("KalmanNet", scene, metric)
    if imm is None or kalmannet is None:
        return None, f"IMM {numbers.fmt(imm)} vs KalmanNet {numbers.fmt(kalmannet)}"
    return imm < kalmannet, f"IMM {numbers.fmt(imm)} {_relation(imm, kalmannet)} KalmanNet {numbers.fmt(kalmannet)}"


def _follow_lower(numbers: _Numbers) -> tuple[bool | None, str]:
    verdicts, parts = [], []
    for name in PAIR:
        pieces = []
        for quantity in ("position", "velocity"):
            follow = numbers.value(name, "follow", f"{quantity}_rmse")
            eight = numbers.value(name, "eight", f"{quantity}_rmse")
            known = follow is not None and eight is not None
            verdicts.append(follow < eight if known else None)
            relation = _relation(follow, eight) if known else "vs"
            pieces.append(f"{quantity} {numbers.fmt(follow)} {relation} {numbers.fmt(eight)}")
        parts.append(f"{name} " + ", ".join(pieces))
    holds = None if None in verdicts else all(verdicts)
    return holds, "follow vs eight: " + "; ".join(parts)


def _imm_wins_components(numbers: _Numbers, scene: str) -> tuple[bool | None, str]:
    pairs = [(numbers.value("IMM", scene, m), numbers.value("KalmanNet", scene, m)) for m in COMPONENT_METRICS]
    known = [(imm, kalmannet) for imm, kalmannet in pairs if imm is not None and kalmannet is not None]
    wins = sum(imm < kalmannet for imm, kalmannet in known)
    text = f"IMM lower on {wins} of {len(known)} MAE/σ components"
    if len(known) < len(pairs):
        # A count over fewer components says nothing about "almost every" of the twelve.
        return None, text + f" ({len(pairs) - len(known)} unknown)"
    return 2 * wins >= len(pairs), text


NOT_RESOLVED = "not resolved"


def _conclusion(claim: str, rule: Callable[["_Numbers"], tuple[bool | None, str]], paper: "_Numbers",
                study: "_Numbers") -> dict:
    """One claim judged by ``rule`` on the paper's numbers and on the study's: on the study's
    means (the text) and on each of its seeds (the verdict, where it has two or more)."""
    paper_holds, paper_text = rule(paper)
    study_holds, study_text = rule(study)
    seeds = [rule(numbers)[0] for numbers in study.seeds()]
    resolved = True
    if len(seeds) > 1:
        study_text += f"; holds on {sum(v is True for v in seeds)} of {len(seeds)} seeds"
        if None in seeds:
            study_holds = None
        elif len(set(seeds)) > 1:
            resolved = False
        else:
            study_holds = seeds[0]
    if paper_holds is None or study_holds is None:
        agrees, verdict = None, "–"
    elif not resolved:
        agrees, verdict = None, NOT_RESOLVED
    else:
        agrees = paper_holds == study_holds
        verdict = "agrees" if agrees else "disagrees"
    return {"claim": claim, "paper": paper_text, "study": study_text, "agrees": agrees, "verdict": verdict}


def headline_conclusions(results: dict, scenes: dict[str, str] | None = None) -> list[dict]:
    """The paper's headline conclusions, each judged on the paper's numbers and on the study's.

    The claims, in order: on ``eight``, the IMM's position, velocity and acceleration RMSE are
    lower than KalmanNet's (three claims); the same on ``follow`` (three); both filters'
    position and velocity RMSE are lower on ``follow`` than on ``eight``; and, per scene, the
    IMM's MAE and σ are lower than KalmanNet's on most of the twelve components (the paper:
    "almost every"; a count of at least half holds).

    The study's side is judged on each seed where ``results`` holds ``<metric>_per_seed``
    values of two or more seeds: it agrees (or disagrees) with the paper only where every
    seed does, else the claim is "not resolved" (the range over seeds straddles it).

    Args:
        results: the study's metrics, as for :func:`paper_comparison`.
        scenes: the study's split for each of the paper's scenes, as for :func:`paper_comparison`.

    Returns:
        One dict per claim: ``claim`` (str), ``paper`` and ``study`` (the numbers behind the
        verdict on each side, str; the study's are its means, and with seeds "holds on k of n
        seeds"), ``agrees`` (True where the study's verdict is the paper's on every seed,
        False where it is not on every seed, None where the seeds differ or either side lacks
        a number) and ``verdict`` ("agrees", "disagrees", "not resolved" or "–").

    Example:
        >>> paper = load_paper_tables()["results"]
        >>> headline_conclusions(paper)[0]
        {'claim': "eight: the IMM's position RMSE is lower than KalmanNet's", 'paper': 'IMM 1.08 < KalmanNet 1.23', 'study': 'IMM 1.08 < KalmanNet 1.23', 'agrees': True, 'verdict': 'agrees'}
        >>> headline_conclusions({})[0]["agrees"] is None
        True
        >>> seeds = {"IMM": {"eight": {"position_rmse": 1.1, "position_rmse_per_seed": [1.0, 1.2]}},
        ...          "KalmanNet": {"eight": {"position_rmse": 1.15, "position_rmse_per_seed": [1.3, 1.0]}}}
        >>> first = headline_conclusions(seeds)[0]
        >>> first["study"], first["verdict"]
        ('IMM 1.1 < KalmanNet 1.15; holds on 1 of 2 seeds', 'not resolved')
    """
    paper, study = _sides(results, scenes)
    conclusions = []
    for scene in DEFAULT_SCENES:
        for quantity in QUANTITIES:
            metric = f"{quantity}_rmse"
            claim = f"{scene}: the IMM's {quantity} RMSE is lower than KalmanNet's"
            rule = lambda numbers, scene=scene, metric=metric: _imm_lower(numbers, scene, metric)  # noqa: E731
            conclusions.append(_conclusion(claim, rule, paper, study))
    claim = "both filters' position and velocity RMSE are lower on follow than on eight"
    conclusions.append(_conclusion(claim, _follow_lower, paper, study))
    for scene in DEFAULT_SCENES:
        claim = f"{scene}: the IMM's MAE and σ are lower than KalmanNet's on (almost) every component"
        conclusions.append(_conclusion(claim, lambda numbers, scene=scene: _imm_wins_components(numbers, scene), paper,
                                       study))
    return conclusions


def conclusions_table(conclusions: list[dict]) -> str:
    """Markdown of :func:`headline_conclusions`: claim | paper | study | verdict ("agrees",
    "disagrees", "not resolved" or "–").

    Example:
        >>> print(conclusions_table([{"claim": "c", "paper": "p", "study": "s", "agrees": None, "verdict": "–"}]))
        | claim | paper | study | verdict |
        |---|---|---|---|
        | c | p | s | – |
    """
    rows = [[c["claim"], c["paper"], c["study"], c["verdict"]] for c in conclusions]
    return markdown_table(["claim", "paper", "study", "verdict"], rows)
