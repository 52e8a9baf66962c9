"""Episode-level checks beside the per-participant tests: counterbalancing, order (block position)
and learning effects, and a logistic model of success with participants as clusters.

Inputs are `StudyData.episodes` (one row per counted test episode: participant, condition, order,
position = the block's place in the participant's sequence, index_in_block, success, total_return)
and the protocol's order table. Tests across positions reuse `ida_analysis.stats` (Friedman with
three or more positions, the paired Wilcoxon with two).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats as sps

from ida_analysis.stats import AnalysisError, WilcoxonOptions, friedman, mean_se, median_iqr, wilcoxon_paired

# Per-participant outcomes compared across block positions: (episode column, name, label).
POSITION_OUTCOMES = [("success", "success_rate", "success rate"), ("total_return", "mean_return", "mean return")]


def counterbalance_notes(episodes: pd.DataFrame, design: list[list[str]] | None) -> tuple[pd.DataFrame, list[str]]:
    """Completers per condition order (every order of the design, 0 where none), and notes when the
    counts are unequal, i.e. conditions are not equally often in each position."""
    per = episodes.drop_duplicates("participant")[["participant", "order"]]
    counts = per["order"].value_counts()
    orders = [" ".join(o) for o in design] if design else []
    extra = [o for o in counts.index if o not in orders]
    table = pd.DataFrame({"order": orders + sorted(extra)})
    table["completers"] = table["order"].map(counts).fillna(0).astype(int)
    table["in_design"] = table["order"].isin(orders) if design else np.nan
    notes = []
    n = len(per)
    if design is None:
        notes.append("The protocol's order table is unknown (its snapshot does not parse): counts are of the "
                      "orders the completers had.")
    if table["completers"].nunique() > 1:
        k = len(table)
        which = f"the {k} condition orders of the design" if design else f"the {k} condition orders seen"
        notes.append(f"Not fully counterbalanced: the {n} completers are spread unequally over {which} ("
                     + ", ".join(f"{c} × {o}" for o, c in zip(table["order"], table["completers"], strict=True))
                     + f"); complete counterbalancing needs each order equally often (a multiple of {k} completers). "
                     "Order effects are then not balanced out of the condition comparisons.")
    if extra and design:
        notes.append(f"{len(extra)} order(s) not in the protocol's order table: {', '.join(extra)}.")
    return table, notes


@dataclass
class PositionResult:
    by_position: pd.DataFrame  # outcome, position, n, median, iqr, mean, se (of per-participant values)
    tests: pd.DataFrame  # outcome, test, n, positions, statistic, df, p_value
    by_condition: pd.DataFrame  # outcome, condition, position, participants, episodes, mean, se
    notes: list[str] = field(default_factory=list)


def position_effects(episodes: pd.DataFrame, conditions: list[str],
                     options: WilcoxonOptions | None = None) -> PositionResult:
    """Outcomes by block position (pooled over conditions: with counterbalancing, each condition is
    equally often in each position) with a test across positions, and by condition × position."""
    rows, tests, cross, notes = [], [], [], []
    positions = sorted(episodes["position"].unique())
    for col, mid, label in POSITION_OUTCOMES:
        per = episodes.groupby(["participant", "position"])[col].mean().unstack("position").reindex(columns=positions)
        for pos in positions:
            vals = per[pos].dropna().to_numpy(float)
            med, _, _, iqr = median_iqr(vals)
            mean, se = mean_se(vals)
            rows.append(dict(measure=mid, outcome=label, position=int(pos), n=vals.size, median=med, iqr=iqr, mean=mean, se=se))
        complete = per.dropna()
        if len(complete) < len(per):
            notes.append(f"{label}: {len(per) - len(complete)} participant(s) without every position left out of "
                         "the test across positions.")
        tests.append(dict(measure=mid, **_position_test(complete, label, options)))
        cell = episodes.groupby(["condition", "position", "participant"])[col].mean()
        for (cond, pos), g in cell.groupby(level=["condition", "position"]):
            mean, se = mean_se(g.to_numpy(float))
            n_eps = int(((episodes["condition"] == cond) & (episodes["position"] == pos)).sum())
            cross.append(dict(measure=mid, outcome=label, condition=cond, position=int(pos), participants=len(g), episodes=n_eps,
                              mean=mean, se=se))
    by_cond = pd.DataFrame(cross)
    if not by_cond.empty:
        by_cond["condition"] = pd.Categorical(by_cond["condition"], [c for c in conditions
                                                                    if c in set(by_cond["condition"])])
        by_cond["measure"] = pd.Categorical(by_cond["measure"], [m for _, m, _ in POSITION_OUTCOMES])
        by_cond = by_cond.sort_values(["measure", "condition", "position"], kind="stable")
        by_cond["measure"] = by_cond["measure"].astype(str)
        by_cond["condition"] = by_cond["condition"].astype(str)
    return PositionResult(pd.DataFrame(rows), pd.DataFrame(tests), by_cond.reset_index(drop=True), notes)


def _position_test(complete: pd.DataFrame, label: str, options: WilcoxonOptions | None) -> dict:
    k, n = complete.shape[1], len(complete)
    base = dict(outcome=label, n=n, positions=" ".join(str(int(c)) for c in complete.columns))
    if k < 2 or n < 2:
        return dict(base, test="none", statistic=np.nan, df=np.nan, p_value=np.nan,
                    note=f"{k} position(s), {n} participant(s) with every position")
    if k == 2:
        res = wilcoxon_paired(complete.iloc[:, 0].to_numpy(), complete.iloc[:, 1].to_numpy(), options)
        return dict(base, test="paired Wilcoxon (first − second)", statistic=res.v, df=np.nan, p_value=res.p_value,
                    note=res.method)
    fr = friedman(complete.to_numpy(float))
    return dict(base, test="Friedman", statistic=fr.statistic, df=fr.df, p_value=fr.p_value,
                note="all values equal" if math.isnan(fr.p_value) else "")


def learning_curve(episodes: pd.DataFrame, conditions: list[str]) -> pd.DataFrame:
    """Success by episode index within blocks (1 = a block's first episode), per condition, pooled
    over participants: episodes, successes, rate and a 95 % Wilson interval."""
    rows = []
    for cond in [c for c in conditions if c in set(episodes["condition"])]:
        sub = episodes[episodes["condition"] == cond]
        for idx, g in sub.groupby("index_in_block"):
            k, n = int(g["success"].sum()), len(g)
            ci = sps.binomtest(k, n).proportion_ci(method="wilson")
            rows.append(dict(condition=cond, index_in_block=int(idx), episodes=n, successes=k, rate=k / n,
                             ci_low=float(ci.low), ci_high=float(ci.high), participants=g["participant"].nunique()))
    return pd.DataFrame(rows, columns=["condition", "index_in_block", "episodes", "successes", "rate", "ci_low",
                                       "ci_high", "participants"])


@dataclass
class ModelResult:
    table: pd.DataFrame  # term, estimate, se, z, p_value, odds_ratio, or_low, or_high
    formula: str
    description: str  # the method in one sentence, with the library version
    n_episodes: int
    n_clusters: int
    working_correlation: float
    warnings: list[str] = field(default_factory=list)


def episode_model(episodes: pd.DataFrame, conditions: list[str]) -> ModelResult:
    """Logistic GEE of episode success on condition (reference: the first condition) and block
    position (reference: the first), participants as clusters, exchangeable working correlation,
    robust (sandwich) standard errors. Raises AnalysisError when the model cannot be estimated."""
    import statsmodels
    import statsmodels.api as sm
    import statsmodels.formula.api as smf

    df = episodes[["participant", "condition", "position", "success"]].copy()
    conds = [c for c in conditions if c in set(df["condition"])]
    n_clusters = df["participant"].nunique()
    if n_clusters < 2:
        raise AnalysisError(f"{n_clusters} participant(s): a clustered model needs at least 2")
    if len(conds) < 2:
        raise AnalysisError("one condition: nothing to compare")
    if df["success"].nunique() < 2:
        raise AnalysisError(f"every counted episode has the same outcome (success = {int(df['success'].iloc[0])}): "
                            "a logistic model of success cannot be estimated")
    df["condition"] = pd.Categorical(df["condition"], conds)
    df["position"] = df["position"].astype(int)
    terms = [f"C(condition, Treatment(reference={conds[0]!r}))"]
    if df["position"].nunique() > 1:
        terms.append("C(position, Treatment(reference=1))")
    formula = "success ~ " + " + ".join(terms)
    caught: list[str] = []
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        try:
            model = smf.gee(formula, groups="participant", data=df, family=sm.families.Binomial(),
                            cov_struct=sm.cov_struct.Exchangeable())
            fit = model.fit(maxiter=100)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
            raise AnalysisError(f"the GEE could not be fitted: {exc}") from None
        caught = sorted({str(x.message).splitlines()[0] for x in w if not issubclass(x.category, DeprecationWarning)})
    params, se = fit.params, fit.bse
    ci = fit.conf_int()
    with np.errstate(over="ignore"):  # separated data: odds ratios overflow to inf (and are flagged below)
        table = _model_table(params, se, fit, ci, conds[0])
    rates = df.groupby("condition", observed=True)["success"].mean()
    extreme = [c for c, r in rates.items() if r in (0.0, 1.0)]
    if extreme:
        caught.append(f"condition(s) {', '.join(map(str, extreme))} with all or no successes: their odds ratios are "
                      "at the edge of the data (separation) and not to be trusted")
    if not np.all(np.isfinite(table[["estimate", "se", "odds_ratio", "or_low", "or_high"]].to_numpy())):
        caught.append("some estimates, standard errors or odds ratios are not finite")
    corr = float(np.asarray(fit.cov_struct.dep_params).ravel()[0]) if np.size(fit.cov_struct.dep_params) else np.nan
    desc = (f"Generalized estimating equations (statsmodels {statsmodels.__version__} `smf.gee`): binomial family, "
            "logit link, participants as clusters with an exchangeable working correlation, robust (sandwich) "
            f"standard errors; {len(df)} episodes of {n_clusters} participants.")
    return ModelResult(table, formula, desc, len(df), n_clusters, corr, caught)


def _model_table(params: pd.Series, se: pd.Series, fit, ci: pd.DataFrame, ref: str) -> pd.DataFrame:
    return pd.DataFrame({
        "term": [_term_name(t, ref) for t in params.index],
        "estimate": params.to_numpy(), "se": se.to_numpy(), "z": fit.tvalues.to_numpy(),
        "p_value": fit.pvalues.to_numpy(), "odds_ratio": np.exp(params.to_numpy()),
        "or_low": np.exp(ci[0].to_numpy()), "or_high": np.exp(ci[1].to_numpy()),
    })


def _term_name(term: str, ref: str) -> str:
    """'C(condition, Treatment(reference='a'))[T.b]' -> 'condition b (vs a)'."""
    if term == "Intercept":
        return f"intercept (condition {ref}, position 1)"
    if term.startswith("C(condition"):
        return f"condition {term.rsplit('[T.', 1)[1].rstrip(']')} (vs {ref})"
    if term.startswith("C(position"):
        return f"position {term.rsplit('[T.', 1)[1].rstrip(']')} (vs 1)"
    return term


@dataclass
class EpisodeChecks:
    """Everything of this module for one study, as the report shows it."""

    order_counts: pd.DataFrame
    design_notes: list[str]
    positions: PositionResult
    learning: pd.DataFrame
    model: ModelResult | None
    model_error: str = ""


def episode_checks(episodes: pd.DataFrame, conditions: list[str], design: list[list[str]] | None,
                   options: WilcoxonOptions | None = None) -> EpisodeChecks:
    """Counterbalancing, order and learning effects and the episode-level model of a study."""
    order_counts, notes = counterbalance_notes(episodes, design)
    model, error = None, ""
    try:
        model = episode_model(episodes, conditions)
    except AnalysisError as exc:
        error = str(exc)
    return EpisodeChecks(order_counts, notes, position_effects(episodes, conditions, options),
                         learning_curve(episodes, conditions), model, error)
