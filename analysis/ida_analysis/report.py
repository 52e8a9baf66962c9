"""Tests over the measures of a study, and the report files: CSV tables, Markdown, HTML, plots.

`analyze(data, options)` runs, for every measure, the paired Wilcoxon test of every pair of
conditions (Holm-adjusted across that measure's pairs), the descriptives per condition and a
Friedman test when there are three or more conditions. `write_report(result, out_dir)` writes
``tests.csv``, ``descriptives.csv``, ``friedman.csv``, ``participants.csv``, ``report.md``,
``report.html`` (plots embedded) and ``plots/*.png``.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from itertools import combinations
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never a display

import markdown  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import scipy  # noqa: E402

from ida_analysis.measures import StudyData  # noqa: E402
from ida_analysis.stats import (  # noqa: E402
    AnalysisError,
    WilcoxonOptions,
    friedman,
    holm,
    mean_se,
    median_iqr,
    wilcoxon_paired,
)

TEST_COLUMNS = [
    "measure", "measure_label", "condition_a", "condition_b", "n", "n_nonzero", "n_zero", "ties",
    "median_a", "q1_a", "q3_a", "iqr_a", "median_b", "q1_b", "q3_b", "iqr_b",
    "statistic", "statistic_name", "v_minus", "w_min", "z", "p_value", "p_holm", "holm_family_size",
    "rank_biserial", "r", "r_n", "method", "zero_method", "correction", "alternative", "note",
]


@dataclass
class AnalysisResult:
    data: StudyData
    options: WilcoxonOptions
    tests: pd.DataFrame
    descriptives: pd.DataFrame
    friedman: pd.DataFrame
    skipped: list[str] = field(default_factory=list)  # measures not tested, with the reason
    dropped: list[str] = field(default_factory=list)  # participants left out of a measure, with why


def _wide(data: StudyData, measure: str, skipped: list[str], dropped: list[str]) -> pd.DataFrame | None:
    """participant × condition table of one measure, checked for complete pairs."""
    sub = data.tidy[data.tidy["measure"] == measure]
    conds = [c for c in data.conditions if c in set(sub["condition"])]
    wide = sub.pivot(index="participant", columns="condition", values="value").reindex(columns=conds)
    missing = wide.isna()
    if missing.any().any():
        if data.on_missing == "error":
            pid = missing.any(axis=1).idxmax()
            cond = missing.loc[pid].idxmax()
            have = [c for c in conds if not missing.at[pid, c]]
            raise AnalysisError(
                f"{data.source}: participant {pid} has no value for condition {cond!r} of measure "
                f"{measure!r} (has {', '.join(have)}); paired tests need every participant in every "
                "condition of a measure"
            )
        bad = wide.index[missing.any(axis=1)].tolist()
        dropped.append(f"{measure}: participant(s) {', '.join(map(str, bad))} left out (no value in "
                       "every condition, e.g. all episodes of a block aborted).")
        wide = wide.dropna()
    if len(conds) < 2:
        skipped.append(f"{measure}: only one condition ({', '.join(conds)}); descriptives only.")
        return wide
    if len(wide) < 2:
        if data.on_missing == "error":
            raise AnalysisError(f"{data.source}: measure {measure!r} has {len(wide)} participant(s) with every "
                                "condition; paired tests need at least 2")
        skipped.append(f"{measure}: {len(wide)} participant(s) with every condition; not tested.")
    return wide


def analyze(data: StudyData, options: WilcoxonOptions | None = None) -> AnalysisResult:
    """All tests and descriptives of a study's measures (see the module docstring)."""
    opt = options or WilcoxonOptions()
    n_participants = data.tidy["participant"].nunique()
    if n_participants < 2:
        raise AnalysisError(f"{data.source}: {n_participants} participant(s); paired tests need at least 2")
    skipped: list[str] = []
    dropped: list[str] = []
    test_rows, desc_rows, fr_rows = [], [], []
    for mid, meas in data.measures.items():
        # Descriptives over every value present (before the complete-pair check).
        sub = data.tidy[data.tidy["measure"] == mid]
        for c in data.conditions:
            vals = sub.loc[sub["condition"] == c, "value"].to_numpy(float)
            if vals.size == 0:
                continue
            med, q1, q3, iqr = median_iqr(vals)
            mean, se = mean_se(vals)
            desc_rows.append(dict(measure=mid, measure_label=meas.label, condition=c, n=int(vals.size),
                                  median=med, q1=q1, q3=q3, iqr=iqr, mean=mean, se=se))
        wide = _wide(data, mid, skipped, dropped)
        if wide is None or wide.shape[1] < 2 or len(wide) < 2:
            continue
        conds = list(wide.columns)
        rows = []
        for a, b in combinations(conds, 2):
            res = wilcoxon_paired(wide[a].to_numpy(), wide[b].to_numpy(), opt)
            ma, q1a, q3a, ia = median_iqr(wide[a])
            mb, q1b, q3b, ib = median_iqr(wide[b])
            rows.append(dict(
                measure=mid, measure_label=meas.label, condition_a=a, condition_b=b, n=res.n,
                n_nonzero=res.n_nonzero, n_zero=res.n_zero, ties=res.ties, median_a=ma, q1_a=q1a,
                q3_a=q3a, iqr_a=ia, median_b=mb, q1_b=q1b, q3_b=q3b, iqr_b=ib, statistic=res.v,
                statistic_name="V (sum of ranks of positive a−b)", v_minus=res.v_minus, w_min=res.w,
                z=res.z, p_value=res.p_value, p_holm=np.nan, holm_family_size=0,
                rank_biserial=res.rank_biserial, r=res.r, r_n=res.r_n_value, method=res.method,
                zero_method=opt.zero_method, correction=opt.correction, alternative=opt.alternative,
                note=res.note,
            ))
        adj = holm([r["p_value"] for r in rows])
        family = int(np.sum(~np.isnan([r["p_value"] for r in rows])))
        for r, ph in zip(rows, adj, strict=True):
            r["p_holm"] = float(ph)
            r["holm_family_size"] = family
        test_rows.extend(rows)
        if len(conds) >= 3:
            fr = friedman(wide.to_numpy())
            fr_rows.append(dict(measure=mid, measure_label=meas.label, conditions=" ".join(conds), n=fr.n,
                                k=fr.k, chi_squared=fr.statistic, df=fr.df, p_value=fr.p_value))
    tests = pd.DataFrame(test_rows, columns=TEST_COLUMNS)
    desc = pd.DataFrame(desc_rows, columns=["measure", "measure_label", "condition", "n", "median", "q1",
                                            "q3", "iqr", "mean", "se"])
    fr = pd.DataFrame(fr_rows, columns=["measure", "measure_label", "conditions", "n", "k", "chi_squared",
                                        "df", "p_value"])
    return AnalysisResult(data, opt, tests, desc, fr, skipped, dropped)


# -- formatting ----------------------------------------------------------------------------------
def _num(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if float(x).is_integer() and abs(x) < 1e6:
        return str(int(x))
    return f"{x:.{digits}g}"


def _p(p: float) -> str:
    if p is None or math.isnan(p):
        return "–"
    return f"{p:.3e}" if p < 0.001 else f"{p:.4g}"


def sentence(row: pd.Series | dict) -> str:
    """The plain-language line for one test."""
    r = dict(row)
    if math.isnan(r["p_value"]):
        return (f"{r['condition_a']} vs {r['condition_b']}, {r['measure_label']}: median {_num(r['median_a'])} "
                f"vs {_num(r['median_b'])}; no test ({r['note']}).")
    return (
        f"{r['condition_a']} vs {r['condition_b']}, {r['measure_label']}: median {_num(r['median_a'])} "
        f"(IQR {_num(r['iqr_a'])}) vs {_num(r['median_b'])} (IQR {_num(r['iqr_b'])}), "
        f"V = {_num(r['statistic'])} (W = min(V+, V−) = {_num(r['w_min'])}), n = {r['n']} pairs "
        f"({r['n_nonzero']} non-zero), p = {_p(r['p_value'])} ({r['method']}), "
        f"p = {_p(r['p_holm'])} (Holm, {r['holm_family_size']} comparison"
        f"{'' if r['holm_family_size'] == 1 else 's'}), "
        f"rank-biserial = {_num(r['rank_biserial'], 2)}, r = Z/√N = {_num(r['r'], 2)} "
        f"(Z = {_num(r['z'], 3)}, N = {r['r_n']})."
    )


def _md_table(df: pd.DataFrame, cols: list[str], fmt: dict | None = None) -> str:
    fmt = fmt or {}
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        cells = []
        for c in cols:
            v = row[c]
            f = fmt.get(c)
            cells.append(f(v) if f else (_num(v) if isinstance(v, float) else str(v)))
        out.append("| " + " | ".join(cells).replace("\n", " ") + " |")
    return "\n".join(out)


# -- plots ---------------------------------------------------------------------------------------
def _paired_plot(result: AnalysisResult, kinds: tuple[str, ...], title: str, path: Path) -> bool:
    data = result.data
    mids = [m for m, meas in data.measures.items() if meas.kind in kinds]
    if not mids:
        return False
    ncol = min(3, len(mids))
    nrow = math.ceil(len(mids) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.6 * nrow), squeeze=False)
    rng = np.random.default_rng(0)
    for ax, mid in zip(axes.flat, mids, strict=False):
        sub = data.tidy[data.tidy["measure"] == mid]
        conds = [c for c in data.conditions if c in set(sub["condition"])]
        wide = sub.pivot(index="participant", columns="condition", values="value").reindex(columns=conds)
        xs = np.arange(len(conds))
        for _, row in wide.iterrows():
            # A small horizontal offset per participant keeps identical lines apart without
            # moving any value off its true height.
            dx = rng.uniform(-0.08, 0.08)
            ax.plot(xs + dx, row.to_numpy(), "-o", color="0.45", alpha=0.55, lw=1, ms=3)
        med = wide.median(axis=0).to_numpy()
        ax.plot(xs, med, "-D", color="C3", lw=2.2, ms=6, label="median", zorder=5)
        ax.set_xticks(xs, conds, rotation=20)
        ax.set_xlim(-0.4, len(conds) - 0.6)
        ax.set_title(f"{data.measures[mid].label} (n = {len(wide)})", fontsize=10)
        values = wide.to_numpy(float)
        if data.measures[mid].kind in ("rate", "intervention") and np.nanmin(values) >= 0 and np.nanmax(values) <= 1:
            ax.set_ylim(-0.05, 1.05)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(mids):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    handles.insert(0, plt.Line2D([], [], color="0.45", marker="o", ms=3, lw=1))
    labels.insert(0, "one participant")
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.legend(handles, labels, loc="upper right", fontsize=8, ncol=2, frameon=False)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _likert_plot(result: AnalysisResult, path: Path) -> bool:
    lk = result.data.likert
    if lk is None or lk.empty:
        # CSV input: rebuild answers from the tidy likert:* measures (one value each).
        rows = result.data.tidy[result.data.tidy["measure"].str.startswith("likert:")]
        if rows.empty:
            return False
        lk = pd.DataFrame({"participant": rows["participant"], "condition": rows["condition"],
                           "item_id": rows["measure"].str.removeprefix("likert:"), "value": rows["value"],
                           "scale_min": np.floor(rows["value"].min()), "scale_max": np.ceil(rows["value"].max())})
    items = list(dict.fromkeys(lk["item_id"]))
    conds = [c for c in result.data.conditions if c in set(lk["condition"])]
    lo = int(np.nanmin(lk["scale_min"].astype(float))) if lk["scale_min"].notna().any() else int(lk["value"].min())
    hi = int(np.nanmax(lk["scale_max"].astype(float))) if lk["scale_max"].notna().any() else int(lk["value"].max())
    levels = list(range(lo, hi + 1))
    mid = (lo + hi) / 2
    colors = plt.get_cmap("RdBu")(np.linspace(0.08, 0.92, len(levels)))
    if len(levels) % 2 == 1:
        colors[len(levels) // 2] = (0.82, 0.82, 0.82, 1.0)  # neutral: grey, visible on white
    labels, shares = [], []
    for item in items:
        for c in conds:
            v = lk[(lk["item_id"] == item) & (lk["condition"] == c)]["value"].round().astype(int)
            if v.empty:
                continue
            labels.append(f"{item} · {c} (n={len(v)})")
            shares.append([100.0 * float((v == lv).sum()) / len(v) for lv in levels])
    if not labels:
        return False
    shares_a = np.array(shares)
    fig, ax = plt.subplots(figsize=(9, 0.42 * len(labels) + 1.6))
    ys = np.arange(len(labels))[::-1]
    # Disagreeing levels stack leftwards from 0, agreeing ones rightwards; a neutral middle level
    # is split half on each side, the usual diverging layout.
    left = np.zeros(len(labels))
    for i, lv in enumerate(levels):
        if lv < mid:
            left -= shares_a[:, i]
        elif lv == mid:
            left -= shares_a[:, i] / 2
    for i, lv in enumerate(levels):
        ax.barh(ys, shares_a[:, i], left=left, color=colors[i], edgecolor="white", height=0.7,
                label=str(lv))
        left = left + shares_a[:, i]
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(ys, labels, fontsize=8)
    ax.set_xlabel("% of answers (left of 0: below the scale midpoint, right: above)")
    lim = max(100.0, float(np.abs(ax.get_xlim()).max()))
    ax.set_xlim(-lim, lim)
    anchors = _likert_anchors(lk, lo, hi)
    ax.legend(title="answer" + (f" ({anchors})" if anchors else ""), ncol=len(levels), fontsize=7,
              loc="upper center", bbox_to_anchor=(0.5, -0.18))
    ax.set_title("Likert items by condition (diverging stacked bars)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _likert_anchors(lk: pd.DataFrame, lo: int, hi: int) -> str:
    """'1 = Strongly disagree, 7 = Strongly agree' from the stored anchors, when all items share them."""
    if "anchors" not in lk.columns:
        return ""
    found = {str(a) for a in lk["anchors"].dropna()}
    if len(found) != 1:
        return ""
    anchors = lk["anchors"].dropna().iloc[0]
    if not isinstance(anchors, dict):
        return ""
    ends = [f"{k} = {anchors[k]}" for k in (str(lo), str(hi)) if k in anchors]
    return ", ".join(ends)


def _intervention_plot(result: AnalysisResult, path: Path) -> bool:
    steps = result.data.steps
    if steps is None or steps.empty:
        return False
    sps = result.data.steps_per_second
    conds = [c for c in result.data.conditions if c in set(steps["condition"])]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    panels = [
        (f"time in episode (s, at {sps:g} steps/s)", steps["t"].to_numpy(float) / sps, None),
        ("lander x (normalised; pads at −0.8…0.8)", steps["obs_x"].to_numpy(float), (-1.0, 1.0)),
        ("lander x − pad x (normalised)", (steps["obs_x"] - steps["obs_goal"]).to_numpy(float), (-1.8, 1.8)),
    ]
    for ax, (xlabel, xs, rng) in zip(axes, panels, strict=True):
        if rng is None:
            limit = result.data.step_limit / sps if result.data.step_limit else 0.0
            rng = (0.0, max(float(np.nanmax(xs)), limit, 1.0 / sps))
        lo, hi = rng
        edges = np.linspace(lo, hi, 31)
        centers = (edges[:-1] + edges[1:]) / 2
        ax2 = ax.twinx()
        for j, c in enumerate(conds):
            sel = (steps["condition"] == c).to_numpy()
            x = np.clip(xs[sel], lo, hi)
            iv = steps["intervened"].to_numpy(bool)[sel]
            n, _ = np.histogram(x, edges)
            k, _ = np.histogram(x[iv], edges)
            with np.errstate(invalid="ignore", divide="ignore"):
                # Bins with under 10 steps would show noise as frequency: left blank.
                frac = np.where(n >= 10, k / np.maximum(n, 1), np.nan)
            ax.plot(centers, frac, "-o", ms=3, color=f"C{j}", label=f"{c} ({int(iv.sum())}/{len(iv)} steps)")
            ax2.bar(centers, n, width=(edges[1] - edges[0]) * 0.9, color=f"C{j}", alpha=0.12)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("fraction of steps intervened (bins ≥ 10 steps)")
        ax2.set_ylabel("steps in bin (bars)", color="0.5")
        ax.set_ylim(-0.02, 1.02)
        ax.set_zorder(ax2.get_zorder() + 1)
        ax.patch.set_visible(False)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle("IDA intervention frequency over episode time and over the lander's x position")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# -- writing -------------------------------------------------------------------------------------
def write_report(result: AnalysisResult, out_dir: str | Path) -> dict[str, Path]:
    """Write every report file into ``out_dir`` (created); returns name → path."""
    out = Path(out_dir)
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    data = result.data
    files: dict[str, Path] = {}
    for name, df in (("tests.csv", result.tests), ("descriptives.csv", result.descriptives),
                     ("friedman.csv", result.friedman), ("participants.csv", data.participants)):
        if df is not None:
            df.to_csv(out / name, index=False)
            files[name] = out / name
    (out / "options.json").write_text(json.dumps(
        {"wilcoxon": asdict(result.options), "scipy": scipy.__version__, "numpy": np.__version__,
         "pandas": pd.__version__, "source": data.source}, indent=2))
    files["options.json"] = out / "options.json"

    figs = []
    if _paired_plot(result, ("rate",), "Outcome rates per participant (lines) and median (red)",
                    plots / "paired_rates.png"):
        figs.append(("Outcome rates, paired per participant", "plots/paired_rates.png"))
    if _paired_plot(result, ("mean", "intervention", "other"), "Per-participant means across conditions",
                    plots / "paired_means.png"):
        figs.append(("Means and intervention rate, paired per participant", "plots/paired_means.png"))
    if _likert_plot(result, plots / "likert.png"):
        figs.append(("Likert items, diverging stacked bars", "plots/likert.png"))
    if _intervention_plot(result, plots / "interventions.png"):
        figs.append(("IDA intervention frequency over time and position", "plots/interventions.png"))

    md = _markdown(result, figs)
    (out / "report.md").write_text(md)
    files["report.md"] = out / "report.md"
    (out / "report.html").write_text(_html(md, out))
    files["report.html"] = out / "report.html"
    for _, rel in figs:
        files[rel] = out / rel
    return files


def _markdown(result: AnalysisResult, figs: list[tuple[str, str]]) -> str:
    data, opt = result.data, result.options
    lines = [
        "# Study report", "",
        f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')} from {data.source}.", "",
        "## Data", "",
        *[f"- {s}" for s in data.exclusions],
        *[f"- {s}" for s in data.notes],
        *[f"- {s}" for s in result.dropped],
        *[f"- {s}" for s in result.skipped],
        "", "Conditions:", "",
        *[f"- {data.condition_names.get(c, c)}" for c in data.conditions],
        "", "## Statistical methods", "",
        f"- Paired Wilcoxon signed-rank test of condition_a − condition_b per participant: {opt.describe()}.",
        (f"- Same V and p as R's `{opt.r_equivalent()}`." if opt.method == "r" and opt.zero_method == "wilcox"
         else "- These options have no single R `wilcox.test` equivalent (R uses method rule `r` and drops zeros)."),
        "- Method rule `r`: exact p-value when fewer than 50 non-zero differences and no ties and no zeros; "
        "otherwise the normal approximation with tie-corrected variance"
        + (" and continuity correction" if opt.correction else "") + "; zero differences are "
        + {"wilcox": "dropped before ranking (R's behaviour)", "pratt": "ranked, then dropped (Pratt)",
           "zsplit": "ranked and split half to each sign"}[opt.zero_method] + ".",
        "- V is the sum of the ranks of the positive differences (R's V); W = min(V+, V−) is what SciPy "
        "reports for a two-sided test.",
        "- Holm adjustment across the pairs of conditions of each measure (the family is one measure).",
        "- Rank-biserial: Kerby's (2014) matched-pairs r = (V+ − V−)/(V+ + V−); positive when "
        "condition_a is higher.",
        f"- r = Z/√N with Z the normal-approximation statistic (tie-corrected"
        f"{', continuity-corrected' if opt.correction else ''}, signed like a − b) and N = "
        + {"nonzero": "the number of non-zero pairs", "pairs": "the number of pairs",
           "observations": "the number of observations (2 × pairs)"}[opt.r_n] + ".",
        "- Medians and IQRs (Q3 − Q1) with linear interpolation (R's quantile type 7); rates are per "
        "participant and condition (counted episodes with that outcome / counted episodes).",
        "- Friedman rank-sum test (scipy.stats.friedmanchisquare, tie-corrected, as R's friedman.test) "
        "per measure with three or more conditions.",
        "",
    ]
    if not result.friedman.empty:
        lines += ["## Friedman tests", "",
                  _md_table(result.friedman, ["measure_label", "conditions", "n", "k", "chi_squared", "df",
                                              "p_value"], {"p_value": _p}), ""]
    lines += ["## Pairwise tests", ""]
    for mid in dict.fromkeys(result.tests["measure"]):
        t = result.tests[result.tests["measure"] == mid]
        meas = data.measures[mid]
        lines += [f"### {meas.label}", ""]
        if meas.wording:
            lines += [f"Item: “{meas.wording}”" + (f" (scale {meas.scale_min}–{meas.scale_max})"
                                                    if meas.scale_min is not None else ""), ""]
        lines += [f"- {sentence(r)}" for _, r in t.iterrows()]
        lines += ["", _md_table(t, ["condition_a", "condition_b", "n", "n_nonzero", "median_a", "iqr_a",
                                    "median_b", "iqr_b", "statistic", "p_value", "p_holm", "rank_biserial",
                                    "r", "method"], {"p_value": _p, "p_holm": _p}), ""]
    lines += ["## Descriptives", "",
              _md_table(result.descriptives, ["measure_label", "condition", "n", "median", "q1", "q3", "iqr",
                                              "mean", "se"]), ""]
    if figs:
        lines += ["## Plots", ""]
        for title, rel in figs:
            lines += [f"### {title}", "", f"![{title}]({rel})", ""]
    lines += ["## Files", "",
              "- `tests.csv`: one row per measure and pair of conditions (all columns above and more).",
              "- `descriptives.csv`, `friedman.csv`, `participants.csv` (per participant × condition), "
              "`options.json` (test options and library versions).", ""]
    return "\n".join(lines)


def _html(md: str, out: Path) -> str:
    # The Markdown is ours, but values in it come from data (ids, reasons, labels): HTML in them is
    # escaped first, so it shows as text and never runs (Markdown passes raw HTML through).
    body = markdown.markdown(html.escape(md, quote=False), extensions=["tables"])

    def embed(m: re.Match) -> str:
        # Images inline as base64 so the HTML file is complete on its own.
        src = html.unescape(m.group(1))
        p = out / src
        if not p.exists():
            return m.group(0)
        return f'src="data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}"'

    body = re.sub(r'src="([^"]+\.png)"', embed, body)
    style = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;}"
             "table{border-collapse:collapse;font-size:13px;margin:1em 0;}td,th{border:1px solid #ccc;"
             "padding:3px 6px;text-align:right;}th{background:#f3f3f3;}img{max-width:100%;}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>Study report</title>"
            f"<style>{style}</style></head><body>{body}</body></html>")
