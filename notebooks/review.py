"""Review the planning criteria: planner outputs (a file, a checkpoint, or the first round trained
here), α/β controls, the ranked clips with DE/SC/AU, their distributions and the overlap of the
DE/SC/AU/mixture top-n, review decisions (approve, reject, defer, with a note; stored as
activead.review/v1 and reloaded on reopening), "more like this" (the chosen clip's nearest clips by
the planner's embedding, added to the review queue in one click), and the chosen clip in the
embedded viser view.

    marimo run notebooks/review.py -- --outputs O.npz [--labeled M.json] [--review R.json] [--force]
    python notebooks/review.py --dataroot D --version V --outputs O.npz --alpha 1 --beta 1 --top 10
"""

import marimo

__generated_with = "0.26.0"
app = marimo.App(width="full", app_title="activead: review")

with app.setup:
    import marimo as mo
    import pandas as pd

    from curation import api
    from curation import review as R
    from curation.viz import charts
    from curation.viz import notebook as nb
    from curation.viz.scene3d import legend_html

    nb.script_errors(mo, "review.py")  # as a script: a bad input is one line, exit 2


@app.cell
def _():
    args = nb.notebook_args(mo, {**nb.POOL_ARGS, "outputs": None, "checkpoint": None, "planner": "lidar-bev",
                                 "labeled": None, "alpha": 1.0, "beta": 1.0, "top": 10, "seed": 0,
                                 "train_fraction": 0.1, "gamma": 0.5, "cache": None, "viewer": True,
                                 "review": None, "force": False, "similar_k": 10})
    return (args,)


@app.cell
def _(args):
    pool = nb.open_pool(args["dataroot"], args["version"], args["splits"], args["split"])
    return (pool,)


@app.cell
def _(args):
    outputs_box = mo.ui.text(value=args["outputs"] or "", label="outputs .npz", full_width=True)
    ckpt_box = mo.ui.text(value=args["checkpoint"] or "", label="or a checkpoint", full_width=True)
    train_button = mo.ui.run_button(label="or train the first round")
    mo.vstack([mo.md("## Planner outputs"), mo.hstack([outputs_box, ckpt_box, train_button])])
    return ckpt_box, outputs_box, train_button


@app.cell
def _(args, ckpt_box, outputs_box, pool, train_button):
    import os

    from curation.manifest import labeled_from
    from curation.outputs import load_outputs
    from curation.pool.default import activead_home

    labeled = labeled_from(args["labeled"], pool) if args["labeled"] else []
    outputs, source = None, None
    if outputs_box.value:
        outputs, source = load_outputs(outputs_box.value), outputs_box.value
    elif ckpt_box.value:
        from curation.planner import get_planner

        fitted = get_planner(args["planner"]).load(ckpt_box.value)
        labeled_set = set(labeled)
        unl = [c for c in pool.clip_ids if c not in labeled_set]
        outputs, source = nb.predict(fitted, pool, unl), ckpt_box.value  # progress on the app's console
    elif train_button.value:
        cache = args["cache"] or os.path.join(str(activead_home()), "app", "rounds")
        manifest_path, path = api.first_round(pool, cache, fraction=args["train_fraction"], gamma=args["gamma"],
                                              planner=args["planner"], seed=int(args["seed"]))
        labeled = labeled_from(manifest_path, pool)
        outputs, source = load_outputs(path), path
    mo.stop(outputs is None, mo.md("Give an outputs file or a checkpoint, or train the first round."))
    candidates = nb.covered_clips(pool, outputs, labeled)
    mo.md(f"outputs `{source}`: {outputs.n_frames} key frames; {len(candidates)} unlabeled clips scored, "
          f"{len(labeled)} labeled")
    return candidates, labeled, outputs


@app.cell
def _(args):
    alpha = mo.ui.slider(0.0, 5.0, step=0.1, value=float(args["alpha"]), label="α (SC)", show_value=True)
    beta = mo.ui.slider(0.0, 5.0, step=0.1, value=float(args["beta"]), label="β (AU)", show_value=True)
    top = mo.ui.number(start=1, stop=100000, step=1, value=int(args["top"]), label="top n")
    mo.hstack([alpha, beta, top], justify="start")
    return alpha, beta, top


@app.cell
def _(alpha, beta, candidates, outputs, pool):
    from curation.select import clip_scores

    scores = clip_scores(pool, outputs, candidates, alpha=float(alpha.value), beta=float(beta.value))
    ranked = scores.sort_values("rank")
    return ranked, scores


@app.cell
def _(pool, ranked):
    shown = ranked.join(pool.clips[["scene_name", "subset", "category", "avg_speed"]]).reset_index()
    cols = ["rank", "clip_id", "scene_name", "subset", "category", "avg_speed", "DE", "SC", "AU", "score"]
    table = mo.ui.table(shown[cols], selection="single", page_size=12, label="ranked clips",
                        format_mapping=charts.display_formats(cols))
    mo.vstack([mo.md("## Ranked clips (L = DE + α·SC + β·AU)"), table])
    return (table,)


@app.cell
def _(args, pool):
    from curation.workspace import default_review_path

    review_path = args["review"] or default_review_path(pool)
    get_review, set_review = mo.state(R.open_or_new(review_path, pool, bool(args["force"])))
    return get_review, review_path, set_review


@app.cell
def _():
    get_queue, set_queue = mo.state([])  # clip ids to review next, in order ("more like this" adds to it)
    return get_queue, set_queue


@app.cell
def _(get_queue, get_review, ranked, table):
    decided = get_review().clips
    if len(table.value):
        chosen = str(table.value["clip_id"].iloc[0])
    else:  # the first undecided clip of the queue, else the best-ranked one (the first if all are decided)
        chosen = next((str(c) for c in [*get_queue(), *ranked.index] if str(c) not in decided), str(ranked.index[0]))
    return (chosen,)


@app.cell
def _(chosen, get_review, pool):
    prev = get_review().clips.get(chosen)
    note_box = mo.ui.text_area(value=prev.note if prev else "", label="note", full_width=True, rows=2)
    approve_btn = mo.ui.run_button(label="approve", kind="success", keyboard_shortcut="Ctrl-Alt-a",
                                   tooltip="Ctrl-Alt-A")
    reject_btn = mo.ui.run_button(label="reject", kind="danger", keyboard_shortcut="Ctrl-Alt-r",
                                  tooltip="Ctrl-Alt-R")
    defer_btn = mo.ui.run_button(label="defer", kind="neutral", keyboard_shortcut="Ctrl-Alt-d",
                                 tooltip="Ctrl-Alt-D")
    more_btn = mo.ui.run_button(label="more like this", tooltip="the nearest clips by the planner's embedding")
    state = f"decided **{prev.decision}** by {prev.reviewer} at {prev.time}" if prev else "not decided yet"
    mo.vstack([mo.md(f"## Decide clip `{chosen}` ({pool.clips.loc[chosen, 'scene_name']}): {state}"), note_box,
               mo.hstack([approve_btn, reject_btn, defer_btn, more_btn], justify="start"),
               mo.md("Shortcuts: Ctrl-Alt-A approve, Ctrl-Alt-R reject, Ctrl-Alt-D defer (outside the note box). "
                     "Pick another clip in the table above; without a pick, the review queue's first undecided clip, "
                     "else the best-ranked undecided one.")])
    return approve_btn, defer_btn, more_btn, note_box, reject_btn


@app.cell
def _(args, chosen, labeled, more_btn, outputs, pool, scores):
    from curation.errors import ActiveADError
    from curation.similar import similar_clips

    near = None
    add_btn = mo.ui.run_button(label="add them to the review queue")
    if not more_btn.value:
        similar_view = mo.md("")
    else:
        try:  # the review's own scores (α, β above) beside each neighbour
            near = similar_clips(pool, outputs, chosen, k=int(args["similar_k"]), with_scores=False,
                                 exclude=labeled).join(scores[["DE", "SC", "AU", "score", "rank"]]
                                                       .rename(columns={"rank": "score_rank"}))
        except ActiveADError as e:
            import html

            similar_view = mo.Html(f"<p><b>more like this:</b> {html.escape(str(e))}</p>")  # text, not markdown
        else:
            shown_near = near.reset_index()[["rank", "clip_id", "similarity", "scene_name", "subset", "category",
                                             "avg_speed", "DE", "SC", "AU", "score", "score_rank"]]
            similar_view = mo.vstack([
                mo.md(f"### More like `{chosen}`: the {len(near)} nearest unlabeled clips by cosine of the "
                      "planner's clip embedding"),
                mo.Html(nb.table_html(shown_near, "activead-similar", key="clip_id",
                                      formats=charts.display_formats(shown_near.columns))),
                add_btn])
    similar_view  # noqa: B018  (the cell output)
    return add_btn, near


@app.cell
def _(add_btn, chosen, get_queue, get_review, near, set_queue):
    if add_btn.value and near is not None:  # the chosen clip first (it stays chosen), then its neighbours
        decided_now = get_review().clips
        queued = list(get_queue())
        # the chosen clip always (it is the one under review, decided or not), its neighbours if undecided
        if chosen not in queued:
            queued.append(chosen)
        queued += [c for c in map(str, near.index) if c not in queued and c not in decided_now]
        set_queue(queued)
    return


@app.cell
def _(get_queue, get_review, pool, scores):
    queue_ids = list(get_queue())
    queue_rows = pool.clips.loc[queue_ids, ["scene_name", "subset", "category"]].join(
        scores[["DE", "SC", "AU", "score", "rank"]]).reset_index()
    queue_rows.insert(0, "order", range(1, len(queue_rows) + 1))
    queue_rows["decision"] = [get_review().clips[c].decision if c in get_review().clips else "—"
                              for c in queue_ids]
    mo.vstack([mo.md(f"## Review queue: {len(queue_ids)} clips"
                     + ("" if queue_ids else " (\"more like this\" adds the chosen clip's neighbours here)")),
               mo.Html(nb.table_html(queue_rows, "activead-queue", key="clip_id",
                                 formats=charts.display_formats(queue_rows.columns)))])
    return


@app.cell
def _(approve_btn, chosen, defer_btn, get_review, note_box, reject_btn, review_path, set_review):
    clicked = next((d for d, b in (("approve", approve_btn), ("reject", reject_btn), ("defer", defer_btn))
                    if b.value), None)
    if clicked is not None:
        decided_review = R.decide(get_review(), chosen, clicked, note=note_box.value)
        R.write_review(review_path, decided_review)
        set_review(decided_review)
    return


@app.cell
def _(get_review, pool, review_path):
    rv = get_review()
    counts = rv.counts()
    rows = pd.DataFrame([{"clip_id": c, "scene_name": str(pool.clips.loc[c, "scene_name"]), "decision": d.decision,
                          "note": d.note, "time": d.time, "reviewer": d.reviewer} for c, d in rv.clips.items()],
                        columns=["clip_id", "scene_name", "decision", "note", "time", "reviewer"])
    mo.vstack([mo.md(f"## Decisions: {counts['approve']} approved, {counts['reject']} rejected, "
                     f"{counts['defer']} deferred · `{review_path}`"),
               mo.Html(nb.table_html(rows, "activead-decisions", key="clip_id")),
               mo.md("Export with this review: `activead select ... --review` with this file, or the export "
                     "notebook's review box: rejected clips are never selected, approved ones come first.")])
    return


@app.cell
def _(scores, top):
    n = min(int(top.value), len(scores))
    mo.vstack([
        mo.md("## Criteria"),
        mo.ui.altair_chart(charts.criteria_distributions(scores), chart_selection=False, legend_selection=False),
        mo.hstack([charts.de_sc_scatter(scores, top_n=n), charts.overlap_chart(scores, n)]),
    ])
    return


@app.cell
def _(args, outputs, pool):
    viewer = None
    if args["viewer"] and nb.running_as_app(mo):
        from curation.viz.scene3d import app_viewer

        viewer = app_viewer(pool, outputs=outputs)  # one per app process: the previous one is stopped
    return (viewer,)


@app.cell
def _(chosen, labeled, pool, viewer):
    view = None
    if viewer is not None:
        labels = None
        from curation.oracle import Oracle

        oracle = Oracle(pool)
        if chosen in set(labeled) or oracle.is_free(chosen):
            oracle.reveal([chosen]) if chosen in set(labeled) else None
            labels = oracle.labels([chosen])
        viewer.show_clip(chosen, labels=labels)
        view = mo.Html(f'<iframe src="{viewer.url}" loading="lazy" '  # drawn once scrolled to
                       'style="width:100%;height:640px;border:0"></iframe>')
    mo.vstack([mo.md(f"## Clip `{chosen}` ({pool.clips.loc[chosen, 'scene_name']})"),
               mo.hstack([view or mo.md("(the 3D view runs under `marimo run`)"),
                          mo.vstack([mo.md("**Legend**"), mo.Html(legend_html())])], widths=[4, 1])])
    return


@app.cell
def _(chosen, outputs, pool):
    from curation.viz.scene3d import explain_clip

    explanation = explain_clip(pool, outputs, chosen)
    strip = mo.ui.altair_chart(charts.frame_strip(explanation.frames, explanation.sc_frame, explanation.au_frame),
                               chart_selection=False, legend_selection=False)
    strip  # noqa: B018  (the cell output)
    return explanation, strip


@app.cell
def _(strip, viewer):
    picked = strip.value
    if viewer is not None and len(picked):  # a click on the strip shows that frame
        viewer.set_frame(int(picked["frame"].iloc[0]))
    return


if __name__ == "__main__":
    app.run()
