"""curation.viz.charts: the chart specs carry the library's numbers; PNG export works offline."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from curation.viz import charts
from curation.viz.notebook import allocation_html, budget_from_fraction, comparison_table, notebook_args

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def allocation():
    return pd.DataFrame({"subset": ["DS", "DS", "DR", "NR"], "category": ["S", "L", "S", "O"],
                         "available": [40, 6, 10, 2], "P": [0.5, 0.2, 0.2, 0.1], "quota": [5, 2, 2, 1],
                         "picked": [5, 2, 2, 1]})


@pytest.fixture
def scores():
    rng = np.random.default_rng(3)
    idx = pd.Index([f"clip{i:02d}" for i in range(30)], name="clip_id")
    s = pd.DataFrame({"DE": rng.random(30) * 3, "SC": rng.random(30), "AU": rng.random(30) * 2}, index=idx)
    s["score"] = s["DE"] / 3 + s["SC"] + s["AU"] / 2
    return s


def _values(chart) -> list[dict]:
    spec = chart.to_dict()
    datasets = spec.get("datasets", {})
    return [row for rows in datasets.values() for row in rows]


def test_allocation_chart_has_every_count_and_gamma_in_title(allocation):
    ch = charts.allocation_chart(allocation, gamma=0.35, n=10, tau_c=4)
    spec = ch.to_dict()
    assert "γ = 0.35" in json.dumps(spec["title"], ensure_ascii=False)
    rows = {(r["leaf"], r["kind"]): r["clips"] for r in _values(ch)}
    for r in allocation.itertuples():
        leaf = f"{r.subset}/{r.category}"
        assert rows[(leaf, "available")] == r.available
        assert rows[(leaf, "quota")] == r.quota
        assert rows[(leaf, "picked")] == r.picked


def test_allocation_chart_rejects_a_table_without_quota(allocation):
    with pytest.raises(charts.ChartError, match="quota"):
        charts.allocation_chart(allocation.drop(columns="quota"), gamma=0.5)


def test_speed_chart_marks_exactly_the_picked_clips():
    clips = pd.DataFrame({"subset": ["DS", "DS", "NR"], "category": ["S", "L", "O"], "avg_speed": [1.0, 5.0, 9.0]},
                         index=pd.Index(["a", "b", "c"], name="clip_id"))
    rows = _values(charts.speed_chart(clips, ["b"]))
    assert {r["clip_id"]: r["picked"] for r in rows} == {"a": False, "b": True, "c": False}
    assert {r["clip_id"]: r["leaf"] for r in rows}["c"] == "NR/O"


def test_top_ids_orders_by_value_then_clip_id():
    s = pd.DataFrame({"DE": [1.0, 2.0, 2.0, 0.5]}, index=pd.Index(["d", "c", "b", "a"], name="clip_id"))
    assert charts.top_ids(s, "DE", 3) == ["b", "c", "d"]


def test_overlap_table_counts_set_intersections(scores):
    n = 8
    t = charts.overlap_table(scores, n).set_index(["a", "b"])["overlap"]
    top = {c: set(scores[c].sort_values(ascending=False).index[:n]) for c in ("DE", "SC", "AU")}
    top["mixture"] = set(scores["score"].sort_values(ascending=False).index[:n])
    for a in top:
        assert t[(a, a)] == n
        for b in top:
            assert t[(a, b)] == len(top[a] & top[b]) == t[(b, a)]


def test_criteria_and_scatter_carry_the_scores(scores):
    spec = charts.criteria_distributions(scores).to_dict()
    panels = spec["hconcat"]
    domains = [tuple(p["encoding"]["x"]["scale"]["domain"]) for p in panels]
    assert len(set(domains)) == 4  # each criterion on its own scale
    rows = _values(charts.criteria_distributions(scores))
    for f, dom in zip(["DE", "SC", "AU", "score"], domains, strict=True):
        assert dom == pytest.approx((scores[f].min(), scores[f].max()))
        h = [r for r in rows if r["criterion"] == f]
        assert sum(r["clips"] for r in h) == len(scores)  # every clip in one bin
        assert min(r["lo"] for r in h) == pytest.approx(dom[0]) and max(r["hi"] for r in h) == pytest.approx(dom[1])
    de = np.sort(scores["DE"].to_numpy())
    first = min((r for r in rows if r["criterion"] == "DE"), key=lambda r: r["lo"])
    assert first["clips"] == int(np.sum(de < first["hi"]))
    sc = _values(charts.de_sc_scatter(scores, top_n=5))
    assert sum(r["top"] for r in sc) == 5


@pytest.fixture
def results():
    rows = []
    for s, off in (("random", 1.0), ("activead", 0.5)):
        for b in (10, 20):
            for seed in range(3):
                rows.append({"strategy": s, "budget": b, "seed": seed, "metric": "l2_avg",
                             "value": off + 0.1 * seed - 0.01 * b})
    return pd.DataFrame(rows)


def test_summary_and_metric_curve(results):
    t = charts.summary_table(results, "l2_avg").set_index(["strategy", "budget"])
    assert t.loc[("activead", 10), "mean"] == pytest.approx(0.5 + 0.1 - 0.1)
    assert t.loc[("activead", 10), "std"] == pytest.approx(0.1 * (2 / 3) ** 0.5)  # population std, as REPORT.md
    assert t.loc[("random", 20), "seeds"] == 3
    rows = _values(charts.metric_budget_chart(results, "l2_avg"))
    assert {(r["strategy"], r["budget"]) for r in rows} == {(s, b) for s in ("random", "activead") for b in (10, 20)}
    table = comparison_table(charts.summary_table(results), "l2_avg").set_index("strategy")
    assert table.loc["random", "budget 20"] == "0.9000 ± 0.0816"


def test_a_summary_pools_one_view_only(results):
    """Rows of two eval splits and two kernels (and perception rows, one of whose metrics the kernels
    share) are refused as one mean over seeds; result_view picks one split and one kernel."""
    views = []
    for split, shift in (("val", 0.0), ("test", 1.0)):
        for kernel, k_shift in (("vad", 0.0), ("geometric", 0.5)):
            views.append(results.assign(eval_split=split, evaluation=kernel, value=results["value"] + shift + k_shift))
        views.append(results.assign(eval_split=split, evaluation="perception", metric="frames", value=7.0))
        views.append(results.assign(eval_split=split, evaluation="perception", metric="AP", value=0.25))
    vad_frames = results.assign(eval_split="test", evaluation="vad", metric="frames", value=9.0)
    allr = pd.concat([*views, vad_frames], ignore_index=True)
    assert charts.result_views(allr) == (["test", "val"], ["geometric", "vad"])
    with pytest.raises(charts.ChartError, match=r"rows repeat a \(metric, strategy, budget, seed\).*across eval_split, evaluation"):
        charts.summary_table(allr, "l2_avg")
    one = charts.result_view(allr, "test", "vad")
    t = charts.summary_table(one).set_index(["metric", "strategy", "budget"])
    assert t.loc[("l2_avg", "activead", 10), "mean"] == pytest.approx(0.5 + 1.0)
    assert t.loc[("frames", "random", 10), "mean"] == 9.0     # the kernel's own frames, not perception's
    assert t.loc[("AP", "random", 10), "mean"] == 0.25        # perception kept with the kernel
    assert (t["seeds"] == 3).all()


def test_metric_curve_budgets_in_percent_and_the_full_planner_as_a_reference_line(results):
    frac = results.assign(budget=results["budget"] / 100.0)
    full = pd.DataFrame([{"strategy": "full", "budget": 1.0, "seed": s, "metric": "l2_avg", "value": 0.2 + 0.02 * s}
                         for s in range(3)])
    spec = charts.metric_budget_chart(pd.concat([frac, full]), "l2_avg").to_dict()
    layers = spec["layer"]
    assert layers[1]["encoding"]["x"]["field"] == "budget_pct"
    assert "%" in layers[1]["encoding"]["x"]["title"]
    assert layers[1]["encoding"]["x"]["scale"]["domain"] == [10.0, 20.0]  # not stretched to 100 % by the dot
    rule = next(lay for lay in layers if lay.get("mark", {}).get("type") == "rule")
    assert rule["encoding"]["y"]["field"] == "mean" and "x" not in rule["encoding"]  # horizontal, full width
    band = next(lay for lay in layers if lay.get("mark", {}).get("type") == "rect")
    assert band["encoding"]["y2"]["field"] == "hi"
    rows = spec["datasets"]
    ref = [r for rows_ in rows.values() for r in rows_ if r.get("strategy") == "full"]
    assert ref and ref[0]["mean"] == pytest.approx(0.22) and ref[0]["std"] == pytest.approx(0.02 * (2 / 3) ** 0.5)
    curve = [r for rows_ in rows.values() for r in rows_ if r.get("strategy") == "random"]
    assert sorted({r["budget_pct"] for r in curve}) == [10.0, 20.0]


def test_display_formats_round_only_what_the_table_has():
    assert charts.display_formats(["clip_id", "avg_speed", "DE"]) == {"avg_speed": "{:.2f}", "DE": "{:.3f}"}
    assert charts.DISPLAY_FORMATS["avg_speed"].format(1.9432450000000003) == "1.94"


def test_metric_curve_errors_name_the_field(results):
    with pytest.raises(charts.ChartError, match="metric"):
        charts.metric_budget_chart(results, "collision_avg")
    bad = results.copy()
    bad.loc[4, "value"] = np.nan
    with pytest.raises(charts.ChartError, match="row 4"):
        charts.summary_table(bad)


def test_png_export_offline(tmp_path, allocation, scores, results):
    made = [charts.allocation_chart(allocation, gamma=0.5), charts.overlap_chart(scores, 5),
            charts.metric_budget_chart(results, "l2_avg")]
    for i, ch in enumerate(made):
        path = charts.save_png(ch, str(tmp_path / f"c{i}.png"))
        data = open(path, "rb").read()
        assert data.startswith(PNG) and len(data) > 2000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c0.png", "c1.png", "c2.png"]  # no temp files left


def test_allocation_html_rows_and_cells(allocation):
    h = allocation_html(allocation)
    assert 'class="activead-allocation"' in h
    assert '<tr data-key="DS/L"><td data-col="leaf">DS/L</td>' in h
    assert '<td data-col="quota">5</td>' in h


def test_budget_from_fraction_is_the_cli_rule():
    assert budget_from_fraction(6, 0.5) == 3
    assert budget_from_fraction(700, 0.1) == 70
    assert budget_from_fraction(5, 0.1) == 1  # ⌊0.5 + 0.5⌋
    assert budget_from_fraction(4, 0.1) == 0


class _NoContext:
    @staticmethod
    def cli_args():
        raise RuntimeError("no marimo context")


def test_notebook_args_coerce_and_reject_unknown():
    defaults = {"gamma": 0.5, "tau_c": 4.0, "top": 10, "out": None, "viewer": True}
    a = notebook_args(_NoContext, defaults, ["--gamma", "1", "--tau-c=2", "--out", "m.json", "--viewer", "false"])
    assert a == {"gamma": 1.0, "tau_c": 2.0, "top": 10, "out": "m.json", "viewer": False}
    assert isinstance(a["gamma"], float)
    from curation.viz.notebook import NotebookArgError

    with pytest.raises(NotebookArgError, match="--gama"):
        notebook_args(_NoContext, defaults, ["--gama", "1"])
    with pytest.raises(NotebookArgError, match="--top: value 'many'"):
        notebook_args(_NoContext, defaults, ["--top", "many"])
