"""Benchmark results: the comparison tables (mean ± std over seeds) and metric-vs-budget curves of a
bench ``results.parquet`` (columns strategy, budget, seed, metric, value).

    marimo run notebooks/benchmark.py -- --results bench/out/results.parquet
    python notebooks/benchmark.py --results R.parquet [--png-dir DIR]
"""

import marimo

__generated_with = "0.26.0"
app = marimo.App(width="medium", app_title="activead: benchmark")

with app.setup:
    import os

    import marimo as mo

    from curation.viz import charts
    from curation.viz import notebook as nb


@app.cell
def _():
    args = nb.notebook_args(mo, {"results": "bench/out/results.parquet", "metric": None, "png_dir": None})
    return (args,)


@app.cell
def _(args):
    results_box = mo.ui.text(value=args["results"], label="results.parquet", full_width=True)
    results_box  # noqa: B018  (the cell output)
    return (results_box,)


@app.cell
def _(results_box):
    mo.stop(nb.running_as_app(mo) and not os.path.exists(results_box.value),
            mo.md(f"No results at `{results_box.value}` yet: run a benchmark first (see bench/)."))
    results = nb.read_results(results_box.value)
    metric_names = sorted(set(results["metric"]))
    return metric_names, results


@app.cell
def _(args, metric_names):
    metric = mo.ui.dropdown(metric_names, value=args["metric"] if args["metric"] in metric_names else metric_names[0],
                            label="metric")
    metric  # noqa: B018  (the cell output)
    return (metric,)


@app.cell
def _(metric, results):
    summary = charts.summary_table(results)
    table = nb.comparison_table(summary, metric.value)
    mo.vstack([mo.md(f"## {metric.value}: mean ± std over seeds"), mo.ui.table(table, selection=None),
               charts.metric_budget_chart(results, metric.value)])
    return summary, table


@app.cell
def _(args, metric_names, results):
    pngs = []
    if args["png_dir"]:
        for m in metric_names:
            pngs.append(charts.save_png(charts.metric_budget_chart(results, m),
                                        os.path.join(args["png_dir"], f"{m}_vs_budget.png")))
    mo.md("\n".join(f"- wrote `{p}`" for p in pngs)) if pngs else None
    return (pngs,)


if __name__ == "__main__":
    app.run()
