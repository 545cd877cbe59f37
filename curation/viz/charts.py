"""Altair charts of selections, scores and benchmarks. Every function returns an ``alt.Chart``
(or a layered/concatenated chart); :func:`save_png` writes any of them offline with vl-convert.

Inputs are the library's own tables: a ``Selection.allocation`` (subset, category, available, P,
quota, picked), a scores frame (index clip_id; DE, SC, AU, their ``*_norm`` and ``score``), a
bench ``results.parquet`` (strategy, budget, seed, metric, value).
"""

from __future__ import annotations

import altair as alt
import numpy as np
import pandas as pd

from curation.errors import ActiveADError
from curation.io import atomic_write_bytes

SUBSET_ORDER = ["DS", "DR", "NS", "NR"]
CATEGORY_ORDER = ["S", "L", "R", "O"]
ALLOC_COLUMNS = ("subset", "category", "available", "quota", "picked")
CRITERIA = ("DE", "SC", "AU")
RESULT_COLUMNS = ("strategy", "budget", "seed", "metric", "value")


class ChartError(ActiveADError):
    """A table handed to a chart lacks what the chart draws."""


def _need(df: pd.DataFrame, cols, what: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise ChartError(f"{what}: column(s) {missing} missing (have {list(df.columns)})")


# ------------------------------------------------------------------ selection
def allocation_long(allocation: pd.DataFrame) -> pd.DataFrame:
    """The allocation as long rows (subset, category, leaf, kind ∈ available/quota/picked, clips)."""
    _need(allocation, ALLOC_COLUMNS, "allocation")
    a = allocation.copy()
    a["leaf"] = a["subset"].astype(str) + "/" + a["category"].astype(str)
    long = a.melt(id_vars=["subset", "category", "leaf"], value_vars=["available", "quota", "picked"],
                  var_name="kind", value_name="clips")
    long["clips"] = long["clips"].astype(int)
    return long


def allocation_chart(allocation: pd.DataFrame, gamma: float, n: int | None = None,
                     tau_c: float | None = None) -> alt.Chart:
    """Bars per subset × category: clips available, quota and picked; γ (and n0, τc) in the title."""
    long = allocation_long(allocation)
    title = f"Ego-Diversity allocation, γ = {gamma:g}"
    if n is not None:
        title += f", n0 = {int(n)}"
    if tau_c is not None:
        title += f", τc = {tau_c:g}"
    base = alt.Chart(long).encode(
        x=alt.X("kind:N", title=None, sort=["available", "quota", "picked"], axis=alt.Axis(labels=False, ticks=False)),
        y=alt.Y("clips:Q", title="clips"),
        color=alt.Color("kind:N", sort=["available", "quota", "picked"],
                        scale=alt.Scale(range=["#bbbbbb", "#4c78a8", "#e45756"]), title=None),
        tooltip=["subset", "category", "kind", "clips"],
    )
    bars = base.mark_bar()
    text = base.mark_text(dy=-6, fontSize=9).encode(text="clips:Q")
    return (bars + text).properties(width=60, height=140).facet(
        column=alt.Column("category:N", sort=CATEGORY_ORDER, title="category"),
        row=alt.Row("subset:N", sort=SUBSET_ORDER, title="subset"),
    ).properties(title=title).resolve_scale(y="independent")


def speed_chart(clips: pd.DataFrame, picked_ids=(), max_clips: int = 20000) -> alt.Chart:
    """avg_speed (m/s) of every clip per leaf (subset/category), the picked clips marked in red.

    ``clips`` is ``pool.clips`` (category for the τc in use); ``picked_ids`` the selected clip ids.
    """
    _need(clips, ("subset", "category", "avg_speed"), "clips")
    c = clips[["subset", "category", "avg_speed"]].copy()
    c["clip_id"] = clips.index.astype(str)
    c["leaf"] = c["subset"].astype(str) + "/" + c["category"].astype(str)
    c["picked"] = c["clip_id"].isin(set(map(str, picked_ids)))
    if len(c) > max_clips:  # keep every picked clip, thin the rest deterministically
        rest = c[~c["picked"]]
        c = pd.concat([c[c["picked"]], rest.iloc[:: int(np.ceil(len(rest) / max_clips))]])
    leaves = [f"{s}/{k}" for s in SUBSET_ORDER for k in CATEGORY_ORDER if f"{s}/{k}" in set(c["leaf"])]
    base = alt.Chart(c).encode(
        x=alt.X("avg_speed:Q", title="average speed (m/s)"),
        y=alt.Y("leaf:N", sort=leaves, title="subset/category"),
        tooltip=["clip_id", "leaf", alt.Tooltip("avg_speed:Q", format=".2f"), "picked"],
    )
    every = base.mark_tick(color="#999999", opacity=0.6, thickness=1)
    picked = base.transform_filter("datum.picked").mark_point(color="#e45756", filled=True, size=50)
    return (every + picked).properties(width=420, height=max(60, 22 * len(leaves)),
                                       title=f"speed per leaf, {int(c['picked'].sum())} picked clips marked")


# ------------------------------------------------------------------ criteria
def _scores_frame(scores: pd.DataFrame) -> pd.DataFrame:
    _need(scores, CRITERIA, "scores")
    s = scores.copy()
    s["clip_id"] = s.index.astype(str)
    return s


CRITERION_TITLES = {"DE": "DE (m)", "SC": "SC", "AU": "AU", "score": "score L"}
#: display formats of the tables the notebooks show (files keep full precision)
DISPLAY_FORMATS = {"avg_speed": "{:.2f}", "DE": "{:.3f}", "SC": "{:.3f}", "AU": "{:.3f}", "score": "{:.3f}",
                   "DE_norm": "{:.3f}", "SC_norm": "{:.3f}", "AU_norm": "{:.3f}", "P": "{:.3f}", "speed": "{:.2f}",
                   "similarity": "{:.3f}"}


def display_formats(columns) -> dict:
    """``{column: format}`` of :data:`DISPLAY_FORMATS` for the ``columns`` a table has (for
    ``mo.ui.table(format_mapping=...)``)."""
    return {c: DISPLAY_FORMATS[c] for c in columns if c in DISPLAY_FORMATS}


def value_domain(values) -> list[float]:
    """[lo, hi] of the finite ``values`` (a unit-wide domain around a constant; [0, 1] when none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return [0.0, 1.0]
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    return [lo, hi]


def _short(v: float) -> str:
    """3 significant digits; 0 for what is 0 but for rounding."""
    return "0" if abs(v) < 1e-9 else f"{v:.3g}"


def histogram(values, domain, bins: int) -> pd.DataFrame:
    """``bins`` equal bins over ``domain`` of the finite ``values``: columns lo, hi, clips."""
    v = np.asarray(values, dtype=float)
    counts, edges = np.histogram(v[np.isfinite(v)], bins=max(int(bins), 1), range=tuple(domain))
    return pd.DataFrame({"lo": edges[:-1], "hi": edges[1:], "clips": counts.astype(int)})


def criteria_distributions(scores: pd.DataFrame, bins: int = 30) -> alt.Chart:
    """A histogram of each raw criterion (DE m, SC, AU) and the combined score over the scored clips,
    each on its own x scale (domain: the criterion's min to max, ``bins`` bins within it)."""
    s = _scores_frame(scores)
    cols = [c for c in (*CRITERIA, "score") if c in s.columns]
    panels = []
    for c in cols:
        dom = value_domain(s[c])
        name = CRITERION_TITLES.get(c, c)
        h = histogram(s[c], dom, bins).assign(criterion=c)
        panels.append(alt.Chart(h).mark_bar(color="#4c78a8", binSpacing=0).encode(
            x=alt.X("lo:Q", bin="binned", title=name, scale=alt.Scale(domain=dom, nice=False),
                    axis=alt.Axis(format=".3~g", tickCount=5)),
            x2="hi:Q", y=alt.Y("clips:Q", title="clips"),
            tooltip=[alt.Tooltip("lo:Q", format=".3f", title=f"{name} from"),
                     alt.Tooltip("hi:Q", format=".3f", title="to"), "clips:Q"],
        ).properties(width=180, height=120, title=f"{name}: {_short(dom[0])} to {_short(dom[1])}"))
    return alt.hconcat(*panels).properties(title="criteria distributions, each on its own scale")


FRAME_PICK = "frame_pick"  # the selection a click on the frame strip makes (field "frame")


def frame_strip(frames: pd.DataFrame, sc_frame: int | None = None, au_frame: int | None = None,
                current: int | None = None) -> alt.Chart:
    """A clip's per-frame DE (m), SC and AU as a heat strip (x the key frame, 1-based; colour the value as
    a share of the clip's largest), the frames that carry its SC and AU marked, the ``current`` frame
    outlined. A click selects a frame (selection :data:`FRAME_PICK`, field ``frame``, 0-based).

    ``frames``: columns frame (0-based), DE, SC, AU (:func:`curation.viz.scene3d.explain_clip`)."""
    _need(frames, ("frame", *CRITERIA), "frames")
    f = frames[["frame", *CRITERIA]].copy()
    long = f.melt(id_vars=["frame"], value_vars=list(CRITERIA), var_name="criterion", value_name="value")
    peak = long.groupby("criterion")["value"].transform(lambda v: v.max() if np.isfinite(v).any() and v.max() > 0 else 1)
    long["share"] = (long["value"] / peak).fillna(0.0)
    long["key_frame"] = long["frame"] + 1
    long["mark"] = ""
    for crit, fr in (("SC", sc_frame), ("AU", au_frame)):
        if fr is not None:
            long.loc[(long["criterion"] == crit) & (long["frame"] == fr), "mark"] = "▼"
    long["current"] = long["frame"] == (-1 if current is None else int(current))
    pick = alt.selection_point(fields=["frame"], on="click", name=FRAME_PICK, empty=False)
    base = alt.Chart(long).encode(
        x=alt.X("key_frame:O", title="key frame (click to show it)", axis=alt.Axis(labelAngle=0, labelOverlap=True)),
        y=alt.Y("criterion:N", sort=list(CRITERIA), title=None))
    cells = base.mark_rect(stroke="#e6007e").encode(
        color=alt.Color("share:Q", scale=alt.Scale(scheme="oranges", domain=[0, 1]), title="share of clip max"),
        strokeWidth=alt.condition("datum.current", alt.value(2.5), alt.value(0)),
        tooltip=["key_frame:O", "criterion:N", alt.Tooltip("value:Q", format=".3f")]).add_params(pick)
    marks = base.mark_text(color="#e6007e", fontSize=11, fontWeight="bold").encode(text="mark:N")
    return (cells + marks).properties(width=max(240, 14 * int(f["frame"].max() + 1 if len(f) else 1)), height=66,
                                      title="per-frame DE (m), SC, AU; ▼ the frame carrying the clip's SC / AU")


def de_sc_scatter(scores: pd.DataFrame, top_n: int | None = None) -> alt.Chart:
    """DE (m) × SC per clip, coloured by AU; with ``top_n`` the combined score's top n are circled."""
    s = _scores_frame(scores)
    if top_n is not None and "score" in s.columns:
        s["top"] = s["clip_id"].isin(top_ids(scores, "score", top_n))
    else:
        s["top"] = False
    tips = ["clip_id", *[alt.Tooltip(f"{c}:Q", format=".3f") for c in CRITERIA]]
    if "score" in s.columns:
        tips.append(alt.Tooltip("score:Q", format=".3f"))
    pts = alt.Chart(s).mark_circle(size=45, opacity=0.85).encode(
        x=alt.X("DE:Q", title="DE (m)"), y=alt.Y("SC:Q", title="SC"),
        color=alt.Color("AU:Q", scale=alt.Scale(scheme="viridis"), title="AU"), tooltip=tips)
    ring = alt.Chart(s).transform_filter("datum.top").mark_point(size=140, color="#e45756", strokeWidth=1.5) \
        .encode(x="DE:Q", y="SC:Q")
    return (pts + ring).properties(width=360, height=280, title="DE × SC, colour AU")


def top_ids(scores: pd.DataFrame, column: str, n: int) -> list[str]:
    """The n clip ids with the largest ``column`` (ties by clip id), as the selection orders them."""
    _need(scores, (column,), "scores")
    t = pd.DataFrame({"v": scores[column].to_numpy(dtype=float), "id": scores.index.astype(str)})
    t = t.sort_values(["v", "id"], ascending=[False, True], kind="mergesort")
    return t["id"].iloc[: max(int(n), 0)].tolist()


def overlap_table(scores: pd.DataFrame, n: int) -> pd.DataFrame:
    """|top-n(a) ∩ top-n(b)| for a, b in DE, SC, AU, mixture (the combined ``score``); long rows."""
    sets = {c: set(top_ids(scores, c, n)) for c in CRITERIA}
    sets["mixture"] = set(top_ids(scores, "score", n))
    names = list(sets)
    rows = [{"a": a, "b": b, "overlap": len(sets[a] & sets[b])} for a in names for b in names]
    return pd.DataFrame(rows)


def overlap_chart(scores: pd.DataFrame, n: int) -> alt.Chart:
    """Heat map of the pairwise overlap of the DE/SC/AU/mixture top-n clip sets."""
    t = overlap_table(scores, n)
    order = [*CRITERIA, "mixture"]
    base = alt.Chart(t).encode(x=alt.X("a:N", sort=order, title=None), y=alt.Y("b:N", sort=order, title=None))
    heat = base.mark_rect().encode(color=alt.Color("overlap:Q", scale=alt.Scale(scheme="blues", domain=[0, max(n, 1)]),
                                                   title="clips"))
    text = base.mark_text(fontSize=13).encode(
        text="overlap:Q",
        color=alt.condition(f"datum.overlap > {max(n, 1) / 2}", alt.value("white"), alt.value("black")))
    return (heat + text).properties(width=220, height=220, title=f"overlap of top-{int(n)} sets")


# ------------------------------------------------------------------ benchmarks
def check_results(results: pd.DataFrame, where: str = "results") -> pd.DataFrame:
    """Validate a bench results table (strategy, budget, seed, metric, value)."""
    _need(results, RESULT_COLUMNS, where)
    bad = ~np.isfinite(pd.to_numeric(results["value"], errors="coerce").to_numpy(dtype=float))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ChartError(f"{where}: field 'value' is not a finite number at row {i} ({results['value'].iloc[i]!r})")
    return results


#: the columns of a bench results table that name a view of it (the split evaluated, the metric kernel)
VIEW_COLUMNS = ("eval_split", "evaluation")


def result_views(results: pd.DataFrame) -> tuple[list[str], list[str]]:
    """(eval splits, planning kernels) present in a bench results table; empty lists for a table
    without those columns (one view)."""
    from curation.benchmark import PERCEPTION  # the perception rows' evaluation (here, not at import)

    splits = sorted(set(results["eval_split"].dropna())) if "eval_split" in results else []
    kernels = sorted(set(results["evaluation"].dropna()) - {PERCEPTION}) if "evaluation" in results else []
    return splits, kernels


def result_view(results: pd.DataFrame, eval_split: str | None = None, kernel: str | None = None) -> pd.DataFrame:
    """The rows of one eval split and one planning kernel (the perception rows kept), so that a
    mean over seeds pools nothing else; None leaves that column as it is."""
    from curation.benchmark import PERCEPTION  # kept with every planning kernel

    r = results
    if eval_split is not None and "eval_split" in r:
        r = r[r["eval_split"] == eval_split]
    if kernel is not None and "evaluation" in r:
        own = r["evaluation"] == kernel
        shared = set(r.loc[own, "metric"])  # a perception row of a metric the kernel has too (frames) goes
        r = r[own | ((r["evaluation"] == PERCEPTION) & ~r["metric"].isin(shared))]
    return r


def summary_table(results: pd.DataFrame, metric: str | None = None) -> pd.DataFrame:
    """Mean and population std over seeds per strategy × budget (× metric), one row each. Each seed must hold
    one value: rows of several eval splits or kernels (:func:`result_view` picks one) are refused."""
    r = check_results(results)
    if metric is not None:
        r = r[r["metric"] == metric]
    key = ["metric", "strategy", "budget", "seed"]
    dup = r.duplicated(key, keep=False)
    if dup.any():
        first = r[dup].iloc[0]
        differ = [c for c in VIEW_COLUMNS if c in r and r[dup][c].nunique() > 1]
        raise ChartError(f"results: {int(dup.sum())} rows repeat a (metric, strategy, budget, seed), e.g. "
                         f"{first['metric']} / {first['strategy']} / {first['budget']} / seed {first['seed']}"
                         f"{' across ' + ', '.join(differ) if differ else ''}: pick one view (eval split, kernel)")
    g = r.groupby(["metric", "strategy", "budget"], observed=True)["value"]
    # the population std (ddof 0), as REPORT.md's and the README's tables print it
    return g.agg(mean="mean", std=lambda v: v.std(ddof=0), seeds="count").reset_index()


FULL_STRATEGY = "full"  # the planner trained on 100 % of the train clips (the bench's reference row)


def metric_budget_chart(results: pd.DataFrame, metric: str, reference: str = FULL_STRATEGY) -> alt.Chart:
    """Mean ``metric`` over seeds vs budget (%) per strategy, with a band of ± one std; the
    ``reference`` strategy (the 100 % planner) as a horizontal dashed line with its ± std band."""
    t = summary_table(results, metric)
    if t.empty:
        have = sorted(set(results["metric"]))
        raise ChartError(f"results: field 'metric' has no rows '{metric}' (have {have})")
    t["std"] = t["std"].fillna(0.0)
    t["lo"], t["hi"] = t["mean"] - t["std"], t["mean"] + t["std"]
    t["budget_pct"] = t["budget"].astype(float) * (100.0 if t["budget"].max() <= 1.0 else 1.0)
    ref, t = t[t["strategy"] == reference], t[t["strategy"] != reference]
    x_dom = value_domain(t["budget_pct"]) if len(t) else [0.0, 100.0]
    base = alt.Chart(t).encode(x=alt.X("budget_pct:Q", title="budget (% of the train clips)",
                                       scale=alt.Scale(domain=x_dom, nice=False), axis=alt.Axis(format=".0f")),
                               color=alt.Color("strategy:N", title="strategy"))
    tips = ["strategy", alt.Tooltip("budget_pct:Q", title="budget %", format=".0f"),
            alt.Tooltip("mean:Q", format=".4f"), alt.Tooltip("std:Q", format=".4f"), "seeds"]
    line = base.mark_line(point=True).encode(y=alt.Y("mean:Q", title=metric, scale=alt.Scale(zero=False)),
                                             tooltip=tips)
    band = base.mark_area(opacity=0.15).encode(y="lo:Q", y2="hi:Q")
    layers = [band, line]
    if len(ref):
        r = ref.iloc[[0]].assign(x0=x_dom[0], x1=x_dom[1], label=f"{reference} (100 %)")
        rb = alt.Chart(r).encode(tooltip=[alt.Tooltip("label:N", title="reference"),
                                          alt.Tooltip("mean:Q", format=".4f"), alt.Tooltip("std:Q", format=".4f")])
        layers += [rb.mark_rect(opacity=0.12, color="#555555").encode(x="x0:Q", x2="x1:Q", y="lo:Q", y2="hi:Q"),
                   rb.mark_rule(strokeDash=[6, 4], color="#333333", size=1.5).encode(y="mean:Q"),
                   rb.mark_text(align="right", dy=-6, fontSize=10, color="#333333").encode(
                       x="x1:Q", y="mean:Q", text="label:N")]
    return alt.layer(*layers).properties(width=380, height=240, title=f"{metric} vs budget")


# ------------------------------------------------------------------ export
def metric_boxes_chart(points: pd.DataFrame, metric: str = "L2_avg") -> alt.Chart:
    """Mean ``metric`` vs the realised boxes labeled (the Oracle's count), one line per strategy, a
    point per budget. points: curation.benchmark.realised_points (strategy, budget, clips, boxes,
    ``metric``)."""
    _need(points, ("strategy", "budget", "boxes", metric), "points")
    t = points[np.isfinite(points[metric].astype(float))]
    if t.empty:
        raise ChartError(f"points: no finite '{metric}' to draw against realised boxes")
    tips = ["strategy", alt.Tooltip("budget:Q", format=".0%"), alt.Tooltip("clips:Q", format=".0f"),
            alt.Tooltip("boxes:Q", format=",.0f"), alt.Tooltip(f"{metric}:Q", format=".4f")]
    return alt.Chart(t).mark_line(point=True).encode(
        x=alt.X("boxes:Q", title="realised boxes labeled (mean over seeds)"),
        y=alt.Y(f"{metric}:Q", title=metric, scale=alt.Scale(zero=False)),
        color=alt.Color("strategy:N", title="strategy"), order="boxes:Q", tooltip=tips,
    ).properties(width=380, height=240, title=f"{metric} vs realised boxes labeled")


def to_png(chart: alt.TopLevelMixin, scale: float = 1.0) -> bytes:
    """PNG bytes of a chart, rendered offline by vl-convert."""
    import vl_convert as vlc

    return vlc.vegalite_to_png(chart.to_json(), scale=scale)


def save_png(chart: alt.TopLevelMixin, path: str, scale: float = 1.0) -> str:
    """Write ``chart`` as a PNG at ``path`` atomically; returns the path."""
    atomic_write_bytes(path, to_png(chart, scale))
    return path
