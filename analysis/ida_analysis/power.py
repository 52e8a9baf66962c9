"""Sample-size planning: the power of the report's paired Wilcoxon tests, by simulation.

A *pool* of participants (pilot data from a study database or a tidy CSV, or participants
simulated with a surrogate pilot, see `simulate_pool`) is resampled: each simulated study draws
``n`` participants with replacement, optionally makes the conditions exchangeable (``null``:
each drawn participant's values are permuted over the conditions, so every difference is noise)
and shifts chosen conditions of chosen measures by a fixed amount, then runs exactly the tests
`ida_analysis.report.analyze` runs (`ida_analysis.stats.pairwise_wilcoxon`: the same options and
Holm family). The power of a comparison is the share of simulated studies whose Holm-adjusted p is
at most α, with a 95 % Wilson interval.

The recommended sample size is the smallest n of the grid whose power reaches the target, rounded
up to a multiple of the number of condition orders so that counterbalancing stays complete.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from ida_study.study.counterbalance import williams
from scipy import stats as sps

from ida_analysis.measures import StudyData
from ida_analysis.stats import AnalysisError, WilcoxonOptions, pairwise_wilcoxon

POWER_COLUMNS = ["measure", "condition_a", "condition_b", "n", "power", "ci_low", "ci_high", "simulations"]
RECOMMENDATION_COLUMNS = ["measure", "condition_a", "condition_b", "n_reaching_target", "recommended_n",
                          "power_at_n", "note"]


@dataclass(frozen=True)
class Shift:
    """Add ``delta`` to every resampled value of ``condition`` in ``measure``."""

    measure: str
    condition: str
    delta: float

    @classmethod
    def parse(cls, text: str) -> Shift:
        """``MEASURE:CONDITION=DELTA``, e.g. ``success_rate:ida=+0.1`` (the measure may hold ':')."""
        head, sep, delta = text.rpartition("=")
        measure, sep2, condition = head.rpartition(":")
        try:
            value = float(delta)
        except ValueError:
            value = float("nan")
        if not sep or not sep2 or not measure or not condition or not math.isfinite(value):
            raise AnalysisError(f"--shift {text!r}: expected MEASURE:CONDITION=DELTA with a finite number, "
                                "e.g. success_rate:ida=0.1")
        return cls(measure, condition, value)


@dataclass
class PowerPlan:
    power: pd.DataFrame  # POWER_COLUMNS
    recommendations: pd.DataFrame  # RECOMMENDATION_COLUMNS
    orders: int
    target: float
    alpha: float
    options: WilcoxonOptions
    pool_sizes: dict[str, int]  # measure -> participants in its pool
    notes: list[str] = field(default_factory=list)


def measure_pools(data: StudyData, measures: Sequence[str] | None = None,
                  notes: list[str] | None = None) -> dict[str, pd.DataFrame]:
    """Per measure, the participant × condition table of the participants with a value in every
    condition (the rows a paired test uses). Measures with fewer than 2 conditions or 2 complete
    participants cannot be planned for; they are named in ``notes``."""
    notes = notes if notes is not None else []
    wanted = list(data.measures) if not measures else list(measures)
    unknown = [m for m in wanted if m not in data.measures]
    if unknown:
        raise AnalysisError(f"{data.source}: no measure {unknown[0]!r}; measures: {', '.join(data.measures)}")
    pools: dict[str, pd.DataFrame] = {}
    for mid in wanted:
        sub = data.tidy[data.tidy["measure"] == mid]
        conds = [c for c in data.conditions if c in set(sub["condition"])]
        wide = sub.pivot(index="participant", columns="condition", values="value").reindex(columns=conds)
        complete = wide.dropna()
        if len(complete) < len(wide):
            notes.append(f"{mid}: {len(wide) - len(complete)} participant(s) without a value in every condition "
                         "left out of the pool.")
        if len(conds) < 2 or len(complete) < 2:
            notes.append(f"{mid}: {len(conds)} condition(s), {len(complete)} complete participant(s); no power "
                         "computed.")
            continue
        pools[mid] = complete
    if not pools:
        raise AnalysisError(f"{data.source}: no measure has 2 conditions and 2 participants with every condition")
    return pools


def _bounds(data: StudyData, mid: str, k: int) -> tuple[float, float]:
    meas = data.measures[mid]
    if meas.kind in ("rate", "intervention"):
        return 0.0, 1.0
    if meas.kind == "likert" and meas.scale_min is not None and meas.scale_max is not None:
        return float(meas.scale_min), float(meas.scale_max)
    if meas.kind == "ranking":
        return 1.0, float(k)
    return -math.inf, math.inf


def wilson(k: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of k successes in n (SciPy's binomtest)."""
    ci = sps.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def plan_power(
    data: StudyData,
    ns: Sequence[int],
    simulations: int = 1000,
    seed: int = 0,
    options: WilcoxonOptions | None = None,
    alpha: float = 0.05,
    target: float = 0.8,
    orders: int = 1,
    null: bool = False,
    shifts: Sequence[Shift] = (),
    measures: Sequence[str] | None = None,
    progress: Callable[[int], None] | None = None,
) -> PowerPlan:
    """Power of every measure's pairwise tests at each n of ``ns`` (see the module docstring).

    Each (measure, n) cell has its own random stream, seeded from ``seed``, the measure's name and
    n, so a cell's result does not depend on which other measures or n are planned. ``progress``
    is called with the number of simulated studies just finished."""
    opt = options or WilcoxonOptions()
    if simulations < 1:
        raise AnalysisError(f"simulations must be at least 1, got {simulations}")
    if not 0 < alpha < 1:
        raise AnalysisError(f"alpha must be in (0, 1), got {alpha}")
    if not 0 < target < 1:
        raise AnalysisError(f"target power must be in (0, 1), got {target}")
    if orders < 1:
        raise AnalysisError(f"the number of condition orders must be at least 1, got {orders}")
    bad_n = [n for n in ns if n < 2]
    if not ns or bad_n:
        raise AnalysisError(f"every n must be at least 2 (a paired test needs 2 pairs), got {list(ns)}")
    ns = sorted(set(int(n) for n in ns))
    notes: list[str] = []
    pools = measure_pools(data, measures, notes)
    for s in shifts:
        if s.measure not in data.measures:
            raise AnalysisError(f"--shift {s.measure}:{s.condition}: no measure {s.measure!r}; measures: "
                                f"{', '.join(data.measures)}")
        if s.measure in pools and s.condition not in pools[s.measure].columns:
            raise AnalysisError(f"--shift {s.measure}:{s.condition}: measure {s.measure!r} has no condition "
                                f"{s.condition!r}; conditions: {', '.join(pools[s.measure].columns)}")
    rows = []
    for mid, pool in pools.items():
        conds = list(pool.columns)
        values = pool.to_numpy(float)
        lo, hi = _bounds(data, mid, len(conds))
        delta = np.zeros(len(conds))
        for s in shifts:
            if s.measure == mid:
                delta[conds.index(s.condition)] += s.delta
        pairs = [(conds[i], conds[j]) for i in range(len(conds)) for j in range(i + 1, len(conds))]
        for n in ns:
            rng = np.random.default_rng([seed, zlib.crc32(mid.encode()), n])
            hits = np.zeros(len(pairs), dtype=int)
            for _ in range(simulations):
                sample = values[rng.integers(0, len(values), size=n)]
                if null:
                    sample = rng.permuted(sample, axis=1)
                if delta.any():
                    sample = np.clip(sample + delta, lo, hi)
                family = pairwise_wilcoxon(sample, opt)
                hits += np.array([p_holm <= alpha for _, _, _, p_holm in family])  # NaN (no test): not rejected
                if progress is not None:
                    progress(1)
            for (a, b), k in zip(pairs, hits, strict=True):
                ci_low, ci_high = wilson(int(k), simulations)
                rows.append(dict(measure=mid, condition_a=a, condition_b=b, n=n, power=k / simulations,
                                 ci_low=ci_low, ci_high=ci_high, simulations=simulations))
    power = pd.DataFrame(rows, columns=POWER_COLUMNS)
    notes += _floor_notes(ns, {len(p.columns) for p in pools.values()}, opt, alpha)
    biggest = max(len(p) for p in pools.values())
    if max(ns) > biggest:
        notes.append(f"The largest n ({max(ns)}) exceeds the pool ({biggest} participants): each simulated study "
                     "then repeats pool participants, so the pool's spread of people bounds what the plan can show; "
                     "a larger pool gives a truer picture at large n.")
    return PowerPlan(power, recommend(power, target, orders), orders, target, alpha, opt,
                     {m: len(p) for m, p in pools.items()}, notes)


def _floor_notes(ns: Sequence[int], ks: set[int], opt: WilcoxonOptions, alpha: float) -> list[str]:
    """Where no data can give a significant result: the smallest p the test can give at n (all n
    differences of one sign and distinct), times the Holm factor of the family, above α."""
    notes = []
    for k in sorted(ks):
        m = k * (k - 1) // 2
        for n in ns:
            d = np.arange(1, n + 1, dtype=float)
            p_min = pairwise_wilcoxon(np.column_stack([d, np.zeros(n)]), opt)[0][2].p_value
            if m * p_min > alpha:
                holm_part = (f", and Holm across {m} pairs makes it at least {min(1.0, m * p_min):.4g}" if m > 1
                             else "")
                notes.append(f"n = {n} with {k} conditions: the smallest p the test can give is {p_min:.4g} (all "
                             f"{n} differences of one sign){holm_part} > α = {alpha:g}: no comparison can be "
                             "significant, whatever the effect.")
    return notes


def recommend(power: pd.DataFrame, target: float, orders: int) -> pd.DataFrame:
    """Per comparison: the smallest n of the grid with power >= target, and that n rounded up to a
    multiple of ``orders`` (the recommendation)."""
    rows = []
    for (mid, a, b), g in power.groupby(["measure", "condition_a", "condition_b"], sort=False):
        g = g.sort_values("n")
        ok = g[g["power"] >= target]
        if ok.empty:
            best = g.iloc[-1]
            rows.append(dict(measure=mid, condition_a=a, condition_b=b, n_reaching_target=np.nan,
                             recommended_n=np.nan, power_at_n=np.nan,
                             note=f"power {best['power']:.2f} at the largest n ({int(best['n'])}); plan a larger n"))
            continue
        n0 = int(ok.iloc[0]["n"])
        rec = orders * math.ceil(n0 / orders)
        at = g[g["n"] == rec]
        note = "" if rec == n0 else f"n = {n0} rounded up to a multiple of {orders} orders"
        if rec != n0 and at.empty:
            note += f"; n = {rec} is not in the grid (add it to --n to see its power)"
        rows.append(dict(measure=mid, condition_a=a, condition_b=b, n_reaching_target=n0, recommended_n=rec,
                         power_at_n=float(at.iloc[0]["power"]) if not at.empty else np.nan,
                         note=note))
    return pd.DataFrame(rows, columns=RECOMMENDATION_COLUMNS)


def design_orders(data: StudyData, override: int | None = None) -> tuple[int, str]:
    """The number of condition orders a complete counterbalancing needs, and where it came from."""
    if override is not None:
        return override, "given with --orders"
    if data.design_orders:
        return len(data.design_orders), "the protocol's order table"
    k = len(data.conditions)
    return len(williams(k)), f"a Williams design for {k} conditions (no protocol known; set --orders)"


def power_plot(plan: PowerPlan, path) -> None:
    """Power against n, one panel per measure, one line per pair, 95 % intervals as bars; the target
    as a dashed line, multiples of the number of orders as grey ticks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mids = list(dict.fromkeys(plan.power["measure"]))
    ncol = min(3, len(mids))
    nrow = math.ceil(len(mids) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.4 * ncol, 3.4 * nrow), squeeze=False)
    for ax, mid in zip(axes.flat, mids, strict=False):
        sub = plan.power[plan.power["measure"] == mid]
        for j, ((a, b), g) in enumerate(sub.groupby(["condition_a", "condition_b"], sort=False)):
            g = g.sort_values("n")
            err = np.vstack([g["power"] - g["ci_low"], g["ci_high"] - g["power"]])
            ax.errorbar(g["n"], g["power"], yerr=err, fmt="-o", ms=4, capsize=3, color=f"C{j}", label=f"{a} vs {b}")
        ax.axhline(plan.target, ls="--", color="k", lw=0.9)
        n_max = int(plan.power["n"].max())
        for m in range(plan.orders, n_max + 1, plan.orders):
            ax.axvline(m, color="0.85", lw=0.8, zorder=0)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xticks(sorted(set(plan.power["n"])))
        ax.set_xlabel("participants (n)")
        ax.set_ylabel(f"power (Holm p ≤ {plan.alpha:g})")
        ax.set_title(mid, fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(mids):]:
        ax.axis("off")
    fig.suptitle(f"Power of the paired Wilcoxon tests (dashed: target {plan.target:g}; grey: multiples of "
                 f"{plan.orders} orders)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plan_markdown(plan: PowerPlan, settings: dict[str, str]) -> str:
    """plan.md: the settings, the recommendation per comparison, the power table."""
    def fmt(v: object) -> str:
        if isinstance(v, float):
            return "–" if math.isnan(v) else (str(int(v)) if v.is_integer() else f"{v:.3f}")
        return str(v)

    def table(df: pd.DataFrame) -> list[str]:
        out = ["| " + " | ".join(df.columns) + " |", "|" + "---|" * len(df.columns)]
        out += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
        return out

    lines = ["# Sample-size plan", "", *[f"- {k}: {v}" for k, v in settings.items()],
             *[f"- {n}" for n in plan.notes], "", "## Recommendation", "",
             f"Smallest n of the grid with power ≥ {plan.target:g} (Holm-adjusted p ≤ {plan.alpha:g}), rounded up "
             f"to a multiple of the {plan.orders} condition orders:", "", *table(plan.recommendations), "",
             "## Power", "", *table(plan.power), "", "![power curves](power.png)", ""]
    return "\n".join(lines)
