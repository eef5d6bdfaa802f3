"""Independent recomputation of the claims that ``bumarl report`` writes into summary.json.

Small hand-made run folders (ball, meta-weighted and meta-longterm, with and without per-agent
settings, with trials missing) are summarised by ``bumarl report`` (through the CLI's entry
function, :func:`bumarl.cli.main`), and every claim of their summary.json is recomputed here
from the CSVs and config.yaml alone, with numpy, scipy.stats, PyYAML and the csv module.
Compared per claim: the value (a p-value, a fraction or Spearman's rho; to 1e-9 relative, or to
the Monte Carlo error where the p-value is a Monte Carlo estimate), ``holds``, "not evaluated"
where a condition or method is missing, and every number that the statement prints, in the
order it prints them (each to its printed precision, a Monte Carlo p also to its Monte Carlo
error; the figure, equation and SPEC references are not counted). The reports are built without
their figures (:func:`no_figures`), which would take nearly all of the time and hold no claims.

The definitions are taken from the README's claim tables, SPEC §4-§6 and the documented
conventions (the docstrings and config field descriptions of ``bumarl.experiments.ball``,
``bumarl.experiments.meta`` and ``bumarl.analysis.stats``: one-sided tests, NaN for fewer than
two values, an infinity, or a spread of the tested quantity that is rounding error, Spearman's
permutation p exact up to 9 settings and Monte Carlo beyond, every agent of the data set, the
last ``max(1, round(last_fraction x episodes reached))`` episodes), not from the bodies of the
claim functions. The permutation p-value is recomputed by enumerating all pairings in integer
arithmetic on doubled ranks, and ``rho > 0.8`` is decided exactly, so ties and a rho of exactly
0.8 are counted as the definitions say.

Mistakes put into bumarl one at a time that the comparison was shown to catch: paired tests
that pair the trials of two conditions by position instead of by trial id (only
:func:`test_missing_trial_is_paired_by_trial_id` catches it), the last episodes rounded half
up, C2 counting the self pairs, C3 on the last episodes instead of the final one, a two-sided
Spearman p, Student's t-test in place of Welch's, and the alpha test against 0.4 instead of 0.5.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import warnings
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import stats
from tests.conftest import read_csv_rows

from bumarl.cli import main as bumarl_main
from bumarl.experiments.ball import EPISODE_COLUMNS, INTEREST_COLUMNS, BallExperiment
from bumarl.experiments.base import INCOMPLETE
from bumarl.experiments.meta import (
    EPOCH_COLUMNS,
    SCORE_COLUMNS,
    MetaLongtermExperiment,
    MetaWeightedExperiment,
)

RTOL = 1e-9

# --------------------------------------------------------------------------- reading


def num(cell: str | None) -> float:
    if cell is None or cell.strip() == "":
        return math.nan
    return float(cell)


def read_config(path: Path) -> dict:
    """config.yaml, by PyYAML."""
    cfg = yaml.safe_load(path.read_text())
    assert isinstance(cfg, dict), path
    return cfg


# --------------------------------------------------------------------------- statistics


def _finite_or_nan(x):
    return float(x) if x is not None and np.isfinite(x) else math.nan


def ttest(kind: str, *args, **kw) -> float:
    """One-sided p of a scipy t-test; NaN per the stats module's rules: fewer than 2, an
    infinity, or a spread that is rounding error (a standard deviation of at most 10 float64
    epsilons of the largest magnitude it comes from) where the test takes its standard error
    from: the differences of a paired test, both samples of Welch's, the one sample."""
    arrs = [np.asarray(a, float) for a in args if not np.isscalar(a)]
    if kind == "rel":
        a, b = arrs
        keep = ~(np.isnan(a) | np.isnan(b))
        a, b = a[keep], b[keep]
        samples = [a, b]
        if len(a) < 2:
            return math.nan
    else:
        samples = [x[~np.isnan(x)] for x in arrs]
        if any(len(x) < 2 for x in samples):
            return math.nan
    if any(np.isinf(x).any() for x in samples):
        return math.nan

    def rounding(x, of):
        return np.std(x) <= 10 * np.finfo(float).eps * max(np.abs(v).max() for v in of)

    if kind == "rel":
        degenerate = rounding(samples[0] - samples[1], samples)
    else:
        degenerate = all(rounding(x, [x]) for x in samples)
    if degenerate:
        return math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if kind == "rel":
            r = stats.ttest_rel(*samples, **kw)
        elif kind == "welch":
            r = stats.ttest_ind(*samples, equal_var=False, **kw)
        elif kind == "1samp":
            r = stats.ttest_1samp(samples[0], args[1], **kw)
        else:
            raise ValueError(kind)
    return _finite_or_nan(r.pvalue)


def _avg_ranks2(x: np.ndarray) -> np.ndarray:
    """2 x average ranks (integers), ties averaged."""
    return np.rint(2 * stats.rankdata(x)).astype(np.int64)


def _defined_pairs(x, y) -> tuple[np.ndarray, np.ndarray] | None:
    """The pairs without a NaN; None where rho is undefined (fewer than 2, a constant side)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    keep = ~(np.isnan(x) | np.isnan(y))
    x, y = x[keep], y[keep]
    if len(x) < 2 or np.all(x == x[0]) or np.all(y == y[0]):
        return None
    return x, y


def spearman_rho(x, y) -> float:
    """Spearman's rho alone (no p), NaN where undefined."""
    pairs = _defined_pairs(x, y)
    return math.nan if pairs is None else float(stats.spearmanr(*pairs).statistic)


MC_THEIRS, MC_MINE = 99_999, 400_000
"""Resamples of bumarl's Monte Carlo Spearman p (its documented SPEARMAN_RESAMPLES) and of
:func:`spearman_exact`'s."""


def mc_tol(p: float) -> float:
    """How far two Monte Carlo estimates of p, bumarl's and this module's, may differ: 4
    standard errors of each (a floor at p(1 - p) = 1e-6 for a p of 0 or 1)."""
    var = max(p * (1 - p), 1e-6)
    return 4 * math.sqrt(var / MC_THEIRS) + 4 * math.sqrt(var / MC_MINE)


def spearman_exact(x, y, alternative: str, mc_seed: int = 12345, mc_n: int = MC_MINE):
    """(rho, p, exact?) of Spearman's rho with a one-sided permutation p.

    Exact enumeration of all n! pairings for n <= 9 (integer arithmetic on doubled
    ranks, so ties at the observed rho are counted exactly); Monte Carlo beyond."""
    pairs = _defined_pairs(x, y)
    if pairs is None:
        return math.nan, math.nan, True
    x, y = pairs
    n = len(x)
    rx, ry = _avg_ranks2(x), _avg_ranks2(y)
    rho = float(stats.spearmanr(x, y).statistic)
    s_obs = int(rx @ ry)
    if n <= 9:  # as documented: exact up to 9 settings, Monte Carlo from 10 on
        perms = np.array(list(itertools.permutations(range(n))), dtype=np.int8)
        s = ry[perms] @ rx
        hit = (s >= s_obs) if alternative == "greater" else (s <= s_obs)
        return rho, float(hit.mean()), True
    rng = np.random.default_rng(mc_seed)
    count = 0
    for _ in range(mc_n // 50_000):
        p = rng.permuted(np.tile(ry, (50_000, 1)), axis=1)
        s = p @ rx
        count += int((s >= s_obs).sum() if alternative == "greater" else (s <= s_obs).sum())
    return rho, count / mc_n, False


def rho_exceeds(x, y, threshold: str) -> bool:
    """Exactly (integer arithmetic on doubled ranks) whether Spearman's rho > threshold,
    a decimal string: rho = 0.8 exactly (ties, or some rank orders) must not hold."""
    pairs = _defined_pairs(x, y)
    if pairs is None:
        return False
    rx, ry = (_avg_ranks2(v).tolist() for v in pairs)
    n = len(rx)
    num_ = n * sum(a * b for a, b in zip(rx, ry, strict=True)) - sum(rx) * sum(ry)
    var_x = n * sum(a * a for a in rx) - sum(rx) ** 2
    var_y = n * sum(b * b for b in ry) - sum(ry) ** 2
    t = Fraction(threshold)
    if t >= 0 and num_ <= 0:
        return False
    if t < 0 and num_ >= 0:
        return True
    # both sides have the same sign: compare squares
    lhs, rhs = Fraction(num_) ** 2, t * t * var_x * var_y
    return lhs > rhs if t >= 0 else lhs < rhs


# --------------------------------------------------------------------------- claims
# each claim: id -> dict(value=float|nan|None-for-not-evaluated, holds=bool, approx=bool,
#                      numbers=[floats that the statement should print])


def _not_evaluated() -> dict:
    return dict(value=None, holds=False, approx=False, numbers=[])


def ball_claims(folder: Path) -> dict[str, dict]:
    cfg = read_config(folder / "config.yaml")
    eps = read_csv_rows(folder / "episodes.csv")
    ints = read_csv_rows(folder / "interests.csv")
    frac = float(cfg["last_fraction"])
    conds = {r["condition"] for r in eps}
    trials = sorted({int(r["trial"]) for r in eps})
    last_ep = max(int(r["episode"]) for r in eps)  # last episode reached (partial runs)
    # The documented rule (last_fraction): the last max(1, round(fraction x episodes reached))
    # episodes, Python's round (half to even).
    n_last = max(1, round(frac * (last_ep + 1)))
    first = last_ep + 1 - n_last
    # by (cond, trial, agent) -> {episode: row}
    idx: dict = {}
    for r in eps:
        key = (r["condition"], int(r["trial"]), int(r["agent"]))
        idx.setdefault(key, {})[int(r["episode"])] = r

    def per_trial(cond, agents, col, episodes):
        """Entry per trial id (so that paired tests pair trials by id), NaN where absent."""
        out = []
        for k in trials:
            vals = [
                num(idx.get((cond, k, a), {}).get(e, {}).get(col)) for a in agents for e in episodes
            ]
            vals = np.array(vals, float)
            out.append(np.nanmean(vals) if np.any(~np.isnan(vals)) else math.nan)
        return np.array(out)

    def paired_means(a, b):
        """The statement's means: over the trials both sides have (the paired test's sample)."""
        both = ~(np.isnan(a) | np.isnan(b))
        return [float(a[both].mean()), float(b[both].mean())] if both.any() else [math.nan] * 2

    last = range(first, last_ep + 1)
    res: dict[str, dict] = {}
    if "interests" in conds:
        left = per_trial("interests", (0, 1), "return", last)
        right = per_trial("interests", (2, 3), "return", last)
        res["C1"] = dict(
            value=ttest("rel", left, right, alternative="greater"),
            approx=False,
            numbers=[float(n_last), *paired_means(left, right)],
        )
        # C2: the interests of the last episode in interests.csv, self pairs not counted
        irows = [r for r in ints if r["condition"] == "interests"]
        fin = max(int(r["episode"]) for r in irows)
        ok = tot = 0
        for r in irows:
            if int(r["episode"]) != fin:
                continue
            o, t = int(r["observer"]), int(r["target"])
            if o == t:
                continue
            z = num(r["zeta"])
            tot += 1
            if (o < 2) == (t < 2):
                ok += bool(z > 0.5)
            else:
                ok += bool(z < -0.5)
        res["C2"] = dict(
            value=ok / tot if tot else math.nan, approx=False, numbers=[0.5, -0.5, 90.0]
        )
    else:
        res["C1"] = _not_evaluated()
        res["C2"] = _not_evaluated()
    if {"interests", "no-interests"} <= conds:
        # C3: final policy scale = the final episode's (README C3 "final policy scale")
        s_int = per_trial("interests", (0, 1), "policy_scale", [last_ep])
        s_no = per_trial("no-interests", (0, 1), "policy_scale", [last_ep])
        res["C3"] = dict(
            value=ttest("rel", s_int, s_no, alternative="less"),
            approx=False,
            numbers=paired_means(s_int, s_no),
        )
        adv_int = per_trial("interests", (0, 1), "return", last) - per_trial(
            "interests", (2, 3), "return", last
        )
        adv_no = per_trial("no-interests", (0, 1), "return", last) - per_trial(
            "no-interests", (2, 3), "return", last
        )
        res["C4"] = dict(
            value=ttest("rel", adv_int, adv_no, alternative="greater"),
            approx=False,
            numbers=[float(n_last), *paired_means(adv_int, adv_no)],
        )
    else:
        res["C3"] = _not_evaluated()
        res["C4"] = _not_evaluated()
    for cid, c in res.items():
        if c["value"] is None:
            continue
        if cid == "C2":
            c["holds"] = bool(c["value"] >= 0.9)
        else:
            c["holds"] = bool(np.isfinite(c["value"]) and c["value"] < 0.05)
    return res


def _split_setting(label: str) -> tuple[str, str | None]:
    parts = label.split()
    agent = None
    for p in parts[1:]:
        if p.startswith("agent="):
            agent = p[len("agent=") :]
    return parts[0], agent


def _final_per_trial(rows, col, last_epochs):
    """{(setting, trial): mean of col over the last `last_epochs` epochs reached}."""
    by: dict = {}
    for r in rows:
        by.setdefault((r["setting"], int(r["trial"])), []).append((int(r["epoch"]), num(r[col])))
    out = {}
    reached = max(e for v in by.values() for e, _ in v)
    lo = reached + 1 - last_epochs
    for key, v in by.items():
        vals = np.array([x for e, x in v if e >= lo], float)
        out[key] = np.nanmean(vals) if np.any(~np.isnan(vals)) else math.nan
    return out, max(lo, 0), reached


def _suffix(method: str | None, agent: str | None) -> str:
    parts = [p for p in (method, agent) if p]
    return f"[{', '.join(parts)}]" if parts else ""


TAG_AGENTS = ("adversary_0", "adversary_1", "adversary_2", "agent_0")
"""simple_tag's agents (§3.5.1.2): one data set and one set of claims each."""


def _agents(cfg: dict) -> list[str | None]:
    """Whose claims a run states: every agent of its data set, also one without rows yet."""
    return list(TAG_AGENTS) if cfg["data"] == "tag" else [None]


LOSS_TRENDS = (
    ("mean_loss_rises_with_w_wm", "train_mean", "greater", ("test_mean", "test_nll_mean")),
    ("worst_loss_falls_with_w_wm", "train_worst", "less", ("test_worst", "test_nll_max")),
)
"""The loss-trend claims: (id, training column, Spearman alternative, test columns printed)."""


def weighted_claims(folder: Path) -> dict[str, dict]:
    cfg = read_config(folder / "config.yaml")
    last_epochs = int(cfg["last_epochs"])
    epochs = read_csv_rows(folder / "epochs.csv")
    scores = read_csv_rows(folder / "scores.csv") if (folder / "scores.csv").exists() else []
    res: dict[str, dict] = {}
    for agent in _agents(cfg):
        for method in ("IDMO+MO", "SPMO+MO"):
            rows = [
                r
                for r in epochs
                if r["method"] == method and _split_setting(r["setting"])[1] == agent
            ]
            sfx = _suffix(method, agent)
            if not rows:
                for k in ("alpha_rises_with_w_wm", *(t[0] for t in LOSS_TRENDS)):
                    res[k + sfx] = _not_evaluated()
                continue
            settings = sorted(
                {r["setting"] for r in rows},
                key=lambda s: float(_split_setting(s)[0].split("=")[1]),
            )
            w = np.array([float(_split_setting(s)[0].split("=")[1]) for s in settings])
            srows = [
                r
                for r in scores
                if r["method"] == method and _split_setting(r["setting"])[1] == agent
            ]

            def trend(col, rows=rows, settings=settings):
                fin, _, _ = _final_per_trial(rows, col, last_epochs)
                return np.array(
                    [np.nanmean([v for (s, _), v in fin.items() if s == st]) for st in settings]
                )

            def test_rho(col, srows=srows, settings=settings, w=w):
                m = np.array(
                    [
                        np.nanmean([num(r[col]) for r in srows if r["setting"] == st] or [math.nan])
                        for st in settings
                    ]
                )
                return spearman_rho(w, m)

            # The final epochs as the statements name them: "the mean of its last n epochs, lo-hi".
            _, lo, hi = _final_per_trial(rows, "alpha_mean", last_epochs)
            window = [float(hi - lo + 1), float(lo), float(hi)]
            a = trend("alpha_mean")
            rho, p, exact = spearman_exact(w, a, "greater")
            res["alpha_rises_with_w_wm" + sfx] = dict(
                value=rho,
                holds=bool(np.isfinite(rho) and rho_exceeds(w, a, "0.8") and p < 0.05),
                approx=False,
                p=p,
                p_exact=exact,
                # a Monte Carlo p is printed as bumarl's estimate: to its Monte Carlo error
                numbers=[*window, a[0], w[0], a[-1], w[-1], p if exact else (p, mc_tol(p)), 0.05],
            )
            for key, column, alternative, test_columns in LOSS_TRENDS:
                rho, p, exact = spearman_exact(w, trend(column), alternative)
                res[key + sfx] = dict(
                    value=p,
                    holds=bool(np.isfinite(p) and p < 0.05),
                    approx=not exact,
                    # then the final models' rho over the whole training split (scores.csv)
                    numbers=[*window, rho, *(test_rho(c) for c in (column, *test_columns))],
                )
    return res


def longterm_claims(folder: Path) -> dict[str, dict]:
    cfg = read_config(folder / "config.yaml")
    last_epochs = int(cfg["last_epochs"])
    horizons = [int(h) for h in cfg["horizons"]]
    h_max = max(horizons)
    epochs = read_csv_rows(folder / "epochs.csv")
    scores = read_csv_rows(folder / "scores.csv") if (folder / "scores.csv").exists() else []
    res: dict[str, dict] = {}
    for agent in _agents(cfg):
        sfx = _suffix(None, agent)

        def test_meta(method, agent=agent):
            return np.array(
                [
                    num(r["test_meta"])
                    for r in scores
                    if r["method"] == method
                    and _split_setting(r["setting"]) == (f"H={h_max}", agent)
                ],
                float,
            )

        sp = test_meta("SPMO+MO")
        for other, key in (("IDMO+MO", "idmo"), ("Mean", "mean")):
            o = test_meta(other)
            cid = f"H{h_max}_spmo_below_{key}{sfx}"
            if len(sp) == 0 or len(o) == 0:
                res[cid] = _not_evaluated()
                continue
            p = ttest("welch", sp, o, alternative="less")
            res[cid] = dict(
                value=p,
                holds=bool(np.isfinite(p) and p < 0.05),
                approx=False,
                numbers=[float(h_max), float(np.mean(sp)), float(np.mean(o))],
            )
        for method, cid in (
            ("SPMO+MO", f"H{h_max}_alpha_above_half{sfx}"),
            ("IDMO+MO", f"H{h_max}_idmo_alpha_above_half{sfx}"),
        ):
            rows = [
                r
                for r in epochs
                if r["method"] == method and _split_setting(r["setting"]) == (f"H={h_max}", agent)
            ]
            if not rows:
                res[cid] = _not_evaluated()
                continue
            fin, lo, hi = _final_per_trial(rows, "alpha_mean", last_epochs)
            x = np.array(list(fin.values()))
            p = ttest("1samp", x, 0.5, alternative="greater")
            res[cid] = dict(
                value=p,
                holds=bool(np.isfinite(p) and p < 0.05),
                approx=False,
                numbers=[
                    float(h_max),
                    float(hi - lo + 1),
                    float(lo),
                    float(hi),
                    np.nanmean(x),
                    0.5,
                ],
            )
    return res


# --------------------------------------------------------------------------- comparison

# A printed number: not part of a word or label ("agent a0", "w_wm"), a sign only where it is
# not a range's dash ("epochs, 2-3"); NaN as Python prints it.
_NUM = re.compile(r"(?<![\w.])[-+]?(?:\d+(?:\.\d+)?(?:e[-+]?\d+)?|nan)(?!\w)")
# References to the dissertation's figures and equations and to SPEC sections, not numbers of
# the run: "(Fig. 3.6/3.8)", "eq. 3.18", "SPEC §5 item 5".
_REFS = re.compile(r"\b(?:Fig|eq)\. \d+(?:\.\d+)?(?:/\d+(?:\.\d+)?)*|SPEC §\d+(?: item \d+)?")


def printed_numbers(statement: str) -> list[tuple[str, float, float]]:
    """(text, value, half a unit of its last printed digit) of each number that the statement
    prints, in order, references left out."""
    out = []
    for s in _NUM.findall(_REFS.sub(" ", statement.replace("−", "-"))):
        if s.lstrip("+-") == "nan":
            out.append((s, math.nan, 0.0))
            continue
        mantissa, _, exp = s.partition("e")
        dec = len(mantissa.split(".")[1]) if "." in mantissa else 0
        out.append((s, float(s), 0.5 * 10.0 ** (int(exp or 0) - dec)))
    return out


def numbers_problem(statement: str, expected: list) -> str | None:
    """None if the statement prints exactly the ``expected`` numbers in this order, each to its
    printed precision (an entry ``(x, tol)``: to ``tol`` more); else what differs. An expected
    NaN must be printed as ``nan``."""
    printed = printed_numbers(statement)
    if len(printed) != len(expected):
        return f"prints {len(printed)} numbers {[t for t, _, _ in printed]}, expected {expected}"
    for k, ((text, v, half), want) in enumerate(zip(printed, expected, strict=True)):
        x, tol = want if isinstance(want, tuple) else (want, 0.0)
        x = float(x)
        if math.isnan(x) or math.isnan(v):
            ok = math.isnan(x) and math.isnan(v)
        else:
            ok = abs(v - x) <= half * 1.0001 + 1e-12 + tol
        if not ok:
            return f"number {k + 1} is {text}, expected {x:.6g}" + (f" ± {tol:.2g}" if tol else "")
    return None


def recompute(folder: Path) -> dict[str, dict]:
    exp = json.loads((folder / "summary.json").read_text())["experiment"]
    claims = {
        "ball": ball_claims,
        "meta-weighted": weighted_claims,
        "meta-longterm": longterm_claims,
    }
    return claims[exp](folder)


def compare(folder: Path, check_numbers: bool = True) -> list[str]:
    folder = Path(folder)
    summ = json.loads((folder / "summary.json").read_text())
    mine = recompute(folder)
    theirs = {c["id"]: c for c in summ["claims"]}
    problems = []
    for cid in sorted(set(mine) | set(theirs)):
        if cid not in theirs:
            problems.append(f"{cid}: missing from summary.json")
            continue
        if cid not in mine:
            problems.append(f"{cid}: in summary.json, not recomputed here")
            continue
        m, t = mine[cid], theirs[cid]
        if m["value"] is None:
            if t["value"] is not None or t["holds"]:
                problems.append(
                    f"{cid}: should be not evaluated, got value={t['value']} holds={t['holds']}"
                )
            continue
        mv = m["value"]
        tv = t["value"]
        if not np.isfinite(mv):
            if tv is not None:
                problems.append(f"{cid}: mine undefined (NaN), theirs {tv}")
        elif tv is None:
            problems.append(f"{cid}: mine {mv!r}, theirs null")
        elif m.get("approx"):
            tol = mc_tol(mv)
            if abs(mv - tv) > tol:
                problems.append(
                    f"{cid}: Monte Carlo p mine {mv:.5f} vs theirs {tv:.5f} (tol {tol:.4f})"
                )
        elif not math.isclose(mv, tv, rel_tol=RTOL, abs_tol=1e-15):
            problems.append(f"{cid}: value mine {mv!r} vs theirs {tv!r}")
        p_mc = mv if m.get("approx") else (m.get("p") if m.get("p_exact") is False else None)
        if m["holds"] != t["holds"] and not (p_mc is not None and abs(p_mc - 0.05) < 0.005):
            problems.append(f"{cid}: holds mine {m['holds']} vs theirs {t['holds']}")
        if check_numbers:
            why = numbers_problem(t["statement"], m["numbers"])
            if why is not None:
                problems.append(f"{cid}: statement {why}: {t['statement']!r}")
    return problems


# --------------------------------------------------------------------------- run folders
# Hand-made run folders (a minimal config.yaml: bumarl fills in the preset's other fields),
# summarised by `bumarl report`, then recomputed here.

# The library's column lists (the reference reads the cells by name). episodes.csv's toy rows
# leave out dropped_steps, as the runs of earlier versions do.
HEADER_E = ",".join(EPISODE_COLUMNS[:-1]) + "\n"
HEADER_I = ",".join(INTEREST_COLUMNS) + "\n"
EPOCH_COLS = ",".join(EPOCH_COLUMNS) + "\n"
SCORE_COLS = ",".join(SCORE_COLUMNS) + "\n"


def bumarl_report(folder: Path) -> None:
    """``bumarl report FOLDER``."""
    assert bumarl_main(["report", str(folder)]) == 0


@pytest.fixture
def no_figures(monkeypatch: pytest.MonkeyPatch) -> None:
    """``bumarl report`` without its figures: every experiment's ``figures`` (which
    ``bumarl.experiments.base`` calls after writing summary.json and whose paths only go into
    report.md) returns none. Drawing them took ~98 % of these tests' time, and the tests check
    the claims only."""
    for experiment in (BallExperiment, MetaWeightedExperiment, MetaLongtermExperiment):
        monkeypatch.setattr(experiment, "figures", lambda self, cfg, tables, out: [])


def _cell(c) -> str:
    if isinstance(c, float):
        return "" if math.isnan(c) else repr(c)
    return str(c)


def _toy_ball(
    tmp: Path, n_trials=4, n_eps=10, conds=("interests", "no-interests"), seed=0, skip=()
):
    """skip: (condition, trial) pairs left out of both CSVs (the folder is then marked as an
    unfinished run's: a finished run's report refuses CSVs with rows missing)."""
    rng = np.random.default_rng(seed)
    tmp.mkdir(parents=True, exist_ok=True)
    if skip:
        (tmp / INCOMPLETE).touch()
    (tmp / "config.yaml").write_text(
        f"experiment: ball\npreset: quick\ntrials: {n_trials}\nepisodes: {n_eps}\n"
        f"last_fraction: 0.25\nconditions: [{', '.join(conds)}]\n"
    )
    with open(tmp / "episodes.csv", "w") as f:
        f.write(HEADER_E)
        for c in conds:
            for k in range(n_trials):
                for e in range(n_eps):
                    lead = rng.normal(0.5 if c == "interests" else 0.2, 0.3) + 0.3 * k
                    scale = rng.uniform(1.5, 2.5)
                    for a in range(4):
                        if (c, k) not in skip:
                            ret = lead if a < 2 else -lead
                            f.write(f"{c},{k},{e},{a},{ret!r},100,0.1,{scale + 0.01 * a!r}\n")
    with open(tmp / "interests.csv", "w") as f:
        f.write(HEADER_I)
        for c in conds:
            for k in range(n_trials):
                for e in range(n_eps):
                    for o in range(4):
                        for t in range(4):
                            z = 1.0 if (o < 2) == (t < 2) else -1.0
                            if (k, o, t) == (0, 0, 1) or (k, o, t) == (1, 2, 2):
                                z = 0.3  # one wrong teammate pair; one self pair (ignored)
                            if (c, k) not in skip:
                                f.write(f"{c},{k},{e},{o},{t},{z}\n")
    return tmp


def _toy_meta(
    tmp: Path,
    kind: str,
    agents=(None,),
    n_trials=4,
    n_epochs=4,
    last_epochs=2,
    seed=0,
    w_wm=(0.0, 0.25, 0.5, 0.75, 1.0),
    slope=0.1,
    worst_slope=1.0,
    falling=(),
):
    """slope, worst_slope: the training L_mean's rise and L_worst's fall per setting (noise 0.1
    and 1); falling: the methods whose E[alpha] tends to fall with the setting."""
    rng = np.random.default_rng(seed)
    tmp.mkdir(parents=True, exist_ok=True)
    if kind == "meta-weighted":
        methods = ["IDMO+MO", "SPMO+MO"]
        settings = [f"w_wm={w:g}" for w in w_wm]
        extra = f"w_wm: [{', '.join(repr(float(w)) for w in w_wm)}]\n"
    else:
        methods, settings = ["SPMO+MO", "IDMO+MO", "Mean", "Worst"], ["H=1", "H=10"]
        extra = "horizons: [1, 10]\n"
    data = "tag" if agents != (None,) else "lunar"
    if data == "tag" and len(agents) < 4:
        # Some of tag's four agents only: what an unfinished run holds (a finished run's
        # report refuses CSVs with rows missing).
        (tmp / INCOMPLETE).touch()
    (tmp / "config.yaml").write_text(
        f"experiment: {kind}\npreset: quick\ndata: {data}\ntrials: {n_trials}\n"
        f"epochs: {n_epochs}\nlast_epochs: {last_epochs}\nmethods: [{', '.join(methods)}]\n" + extra
    )
    with open(tmp / "epochs.csv", "w") as fe, open(tmp / "scores.csv", "w") as fs:
        fe.write(EPOCH_COLS)
        fs.write(SCORE_COLS)
        for ag in agents:
            for m in methods:
                mo = m.endswith("+MO")
                sign = -1 if m in falling else 1
                for si, st in enumerate(settings):
                    label = st + (f" agent={ag}" if ag else "")
                    for k in range(n_trials):
                        for e in range(n_epochs):
                            a = 0.5 + sign * 0.01 * si * e * rng.uniform(-1, 2) if mo else math.nan
                            cells = [
                                m,
                                label,
                                k,
                                e,
                                a,
                                rng.uniform() if mo else math.nan,
                                1 + si * slope + rng.normal(0, 0.1),
                                50 - si * worst_slope + rng.normal(0, 1),
                                rng.normal(),
                                rng.normal(),
                            ]
                            fe.write(",".join(_cell(c) for c in cells) + "\n")
                        sc = [
                            m,
                            label,
                            k,
                            0.5,
                            3 + rng.normal(),
                            40 + rng.normal(),
                            (100 if m == "SPMO+MO" else 130) + rng.normal(0, 10),
                            2.0,
                            30.0,
                            -20 + rng.normal(),
                            5 + rng.normal(),
                        ]
                        fs.write(",".join(_cell(c) for c in sc) + "\n")
    return tmp


# --------------------------------------------------------------------------- tests


def test_spearman_exact_small():
    rho, p, exact = spearman_exact([0, 1, 2, 3, 4], [1, 2, 3, 4, 5], "greater")
    assert exact and math.isclose(rho, 1) and p == 1 / 120
    rho, p, _ = spearman_exact([0, 1, 2, 3, 4], [1, 2, 3, 5, 4], "greater")
    assert math.isclose(rho, 0.9) and p == 5 / 120
    rho, p, _ = spearman_exact([0, 1, 2, 3, 4], [5, 4, 3, 2, 1], "less")
    assert p == 1 / 120
    assert not rho_exceeds([0, 1, 2, 3, 4], [2, 1, 4, 3, 5], "0.8")  # rho == 0.8 exactly
    assert rho_exceeds([0, 1, 2, 3, 4], [1, 2, 3, 5, 4], "0.8")
    assert not rho_exceeds([0, 1, 2, 3, 4], [5, 4, 3, 2, 1], "0.8")  # rho = -1
    assert not rho_exceeds([0, 1, 2, 3, 4], [5, 4, 3, 2, 1], "-0.5")
    assert rho_exceeds([0, 1, 2, 3, 4], [1, 2, 3, 4, 5], "-0.5")
    assert rho_exceeds([0, 1, 2, 3, 4], [2, 4, 3, 1, 5], "-0.5")  # rho = 0.3
    assert rho_exceeds([0, 1, 2, 3, 4], [4, 2, 3, 5, 1], "-0.5")  # rho = -0.3
    assert not rho_exceeds([0, 1, 2, 3, 4], [5, 2, 4, 1, 3], "-0.5")  # rho = -0.5 exactly


def test_spearman_monte_carlo():
    """From 10 pairs on, p is a Monte Carlo estimate: within 4 standard errors of the exact
    share of the 10! pairings, counted here by a dynamic programme over the sums
    sum_i i * y_pi(i) (ranks 0-9, no ties)."""
    n = 10
    top = sum(i * i for i in range(n))
    counts = np.zeros((1 << n, top + 1), np.int64)  # by the set of y-ranks used, the sum
    counts[0, 0] = 1
    for used in range((1 << n) - 1):
        i = bin(used).count("1")  # the next x-rank
        for j in (j for j in range(n) if not used >> j & 1):
            counts[used | 1 << j, i * j :] += counts[used, : top + 1 - i * j]
    dist = counts[-1]
    assert dist.sum() == math.factorial(n)
    y = np.array([3, 0, 5, 9, 2, 7, 1, 4, 6, 8])
    s_obs = int(np.arange(n) @ y)
    for alternative, exact_p in (
        ("greater", dist[s_obs:].sum() / dist.sum()),
        ("less", dist[: s_obs + 1].sum() / dist.sum()),
    ):
        rho, p, exact = spearman_exact(np.arange(n), y, alternative)
        assert not exact and math.isclose(rho, 1 - 6 * ((np.arange(n) - y) ** 2).sum() / 990)
        assert abs(p - exact_p) < 4 * math.sqrt(exact_p * (1 - exact_p) / MC_MINE), alternative


def test_printed_numbers_in_order():
    """Each expected number is matched by the statement's next one, to its printed precision:
    not by another number of the statement (a threshold, a reference)."""
    st = (
        "X, agent a0: the final E[alpha] (the mean of its last 2 epochs, 2-3, trial mean) rises "
        "with w_wm (Fig. 3.6/3.8): from 0.500 at w_wm=0 to 0.568 at w_wm=1; one-sided Spearman "
        "p = 8.33e-05, which must also be < 0.05"
    )
    good = [2, 2, 3, 0.5, 0, 0.568, 1, 8.33e-5, 0.05]
    assert [t for t, _, _ in printed_numbers(st)] == [
        "2", "2", "3", "0.500", "0", "0.568", "1", "8.33e-05", "0.05"
    ]  # fmt: skip
    assert numbers_problem(st, good) is None
    assert numbers_problem(st, [*good[:7], 8.34e-5, 0.05]) is not None  # beyond 3 digits
    assert numbers_problem(st, [*good[:7], (8.4e-5, 1e-6), 0.05]) is None  # a Monte Carlo p
    assert numbers_problem(st, [*good[:7], 0.05, 0.05]) is not None  # p = the threshold
    assert numbers_problem(st, [*good[:3], 0.568, 0, 0.5, *good[6:]]) is not None  # order
    assert numbers_problem(st, good[3:]) is not None  # the epoch window left out
    assert numbers_problem("rho = +nan for", [math.nan]) is None
    assert numbers_problem("rho = +0.100 for", [math.nan]) is not None


def test_toy_ball_by_hand(tmp_path):
    folder = _toy_ball(tmp_path / "b")
    res = ball_claims(folder)
    assert res["C2"]["value"] == 1 - 1 / (4 * 4 * 3)  # self pairs are not counted
    rows = read_csv_rows(folder / "episodes.csv")
    left = [
        np.mean(
            [
                float(r["return"])
                for r in rows
                if r["condition"] == "interests"
                and int(r["trial"]) == k
                and int(r["agent"]) < 2
                and int(r["episode"]) >= 8  # the last round(2.5) = 2 of 10 episodes
            ]
        )
        for k in range(4)
    ]
    expected = stats.ttest_rel(left, [-x for x in left], alternative="greater").pvalue
    assert math.isclose(res["C1"]["value"], expected, rel_tol=1e-12)


def test_toy_runs_match_bumarl(tmp_path, no_figures):
    folders = [
        _toy_ball(tmp_path / "ball"),
        _toy_ball(tmp_path / "ball1", conds=("interests",)),
        _toy_ball(tmp_path / "ball0", conds=("no-interests",)),
        _toy_ball(tmp_path / "ball_gap", skip={("no-interests", 3), ("interests", 3)}),
        _toy_meta(tmp_path / "mw", "meta-weighted"),
        _toy_meta(tmp_path / "ml", "meta-longterm"),
        # tag's agent names: a report refuses settings of agents that the data set lacks
        _toy_meta(tmp_path / "mwt", "meta-weighted", agents=("adversary_0", "agent_0"), n_trials=3),
        _toy_meta(tmp_path / "mlt", "meta-longterm", agents=("adversary_0", "agent_0"), n_trials=3),
    ]
    for f in folders:
        bumarl_report(f)
        assert compare(f) == [], f


def test_missing_trial_is_paired_by_trial_id(tmp_path, no_figures):
    """Interests lacks trial 1, no-interests lacks trial 2: C3/C4 must pair trials 0 and 3
    (and 4, 5) by their id, not by position."""
    f = _toy_ball(tmp_path / "gap", n_trials=6, skip={("interests", 1), ("no-interests", 2)})
    bumarl_report(f)
    assert compare(f) == []


def test_monte_carlo_spearman_matches_bumarl(tmp_path, no_figures):
    """10 w_wm settings, beyond the exact enumeration: the trends' p-values are Monte Carlo
    estimates on both sides, compared to their Monte Carlo error (the value of the loss
    claims, the printed p of the alpha claims); IDMO+MO's E[alpha] falls (rho < 0)."""
    f = _toy_meta(
        tmp_path / "mw10",
        "meta-weighted",
        n_trials=2,
        n_epochs=2,
        last_epochs=1,
        w_wm=tuple(k / 10 for k in range(10)),
        slope=0.02,
        worst_slope=0.2,
        falling=("IDMO+MO",),
    )
    bumarl_report(f)
    mine = recompute(f)
    assert len(mine) == 6
    for cid, c in mine.items():
        if cid.startswith("alpha"):
            assert c["p_exact"] is False, cid
        else:
            assert c["approx"], cid
    assert mine["alpha_rises_with_w_wm[IDMO+MO]"]["value"] < 0
    assert any(0.01 < c["value"] < 0.99 for cid, c in mine.items() if "loss" in cid)
    assert compare(f) == []
