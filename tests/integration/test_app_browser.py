"""The data lead's app in Debian's Chromium (Playwright): the home page `activead app` opens on, review
decisions that reach the manifest, criteria charts on their own scales, the 3D view's legend.

Servers are started and stopped here; screenshots go to test-artifacts/.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from tests.integration import test_browser
from tests.integration.test_notebooks import synthetic_outputs

pytestmark = [pytest.mark.integration, pytest.mark.browser]

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = test_browser.ARTIFACTS
browser_context = test_browser.browser_context  # the fixture: Debian's Chromium, headless
WORKFLOW = ["?file=ego_diversity.py", "?file=review.py", "?file=export_manifest.py", "?file=benchmark.py"]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _until(fn, timeout: float = 60.0, every: float = 0.3):
    """fn() until it returns something truthy (returned) or ``timeout`` s pass (then the last value)."""
    t_end = time.monotonic() + timeout
    v = fn()
    while not v and time.monotonic() < t_end:
        time.sleep(every)
        v = fn()
    return v


def _rows(page, css: str) -> dict[str, dict[str, str]]:
    """{data-key: {data-col: text}} of an activead HTML table on the page."""
    out = {}
    for row in page.locator(f"table.{css} tbody tr").all():
        cells = {c.get_attribute("data-col"): c.inner_text() for c in row.locator("td").all()}
        out[row.get_attribute("data-key")] = cells
    return out


# ------------------------------------------------------------------ home
def test_activead_app_opens_on_the_home_with_the_pool_and_the_workflow_in_order(dataset, browser_context, tmp_path):
    from curation.pool import load_pool

    root, version, _ = dataset
    full = load_pool(root, version)
    pool = full.split("train")  # `activead app` works on the train split
    env = {**os.environ, "ACTIVEAD_HOME": str(tmp_path / "home")}
    console = tmp_path / "console.txt"
    proc = subprocess.Popen([str(Path(sys.executable).parent / "activead"), "app", "--dataroot", root, "--version",
                             version, "--no-train"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=open(console, "w"), text=True)
    try:
        url = None
        t_end = time.monotonic() + 120
        while url is None and time.monotonic() < t_end:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            m = re.search(r"ready at (\S+)", line)
            url = m.group(1) if m else None
        assert url and "?file=home.py" in url, f"no 'ready at' URL on the home page (got {url})"
        page = browser_context.new_page()
        page.goto(url)
        page.wait_for_selector("table.activead-pool tbody tr", timeout=120_000)
        page.screenshot(path=str(ARTIFACTS / "app_home.png"), full_page=True)
        assert page.locator("h1").first.inner_text().strip() == "activead"
        shown = _rows(page, "activead-pool")
        want = pd.crosstab(pool.clips["subset"], pool.clips["category"])
        for subset in want.index:
            for cat in want.columns:
                assert int(shown[subset][cat]) == int(want.loc[subset, cat]), (subset, cat)
            assert int(shown[subset]["all"]) == int(want.loc[subset].sum())
        assert int(shown["all"]["all"]) == len(pool)
        splits = {k: int(v["clips"]) for k, v in _rows(page, "activead-splits").items()}
        assert splits == full.clips["split"].fillna("(none)").value_counts().to_dict()
        assert pool.fingerprint[:16] in page.locator("p.activead-source").inner_text()
        links = page.locator("ol.activead-workflow a")
        assert [a.get_attribute("href") for a in links.all()] == WORKFLOW
        assert [a.inner_text().split("·")[0].strip() for a in links.all()[:3]] == ["1", "2", "3"]
        links.first.click()  # the first step opens in the same app
        page.wait_for_selector("table.activead-allocation tbody tr", timeout=120_000)
        # the server read the pool once, ahead, for every session (they are threads of one process)
        held = _until(lambda: "pool held for the notebooks" in console.read_text(), 60)
        assert held and f"({len(pool)} clips)" in console.read_text(), console.read_text()[-2000:]
        assert console.read_text().count("reading the pool") == 1  # home and ego_diversity did not read it again
    finally:
        _stop(proc)


# ------------------------------------------------------------------ review
@pytest.fixture(scope="module")
def review_server(dataset, tmp_path_factory):
    """(url, review path, pool, outputs path, dataroot, version) of review.py served with a review file."""
    from curation.outputs import save_outputs
    from curation.pool import load_pool
    from curation.viz.scene3d import free_port

    root, version, _ = dataset
    pool = load_pool(root, version)
    d = tmp_path_factory.mktemp("review")
    out = str(d / "outputs.npz")
    save_outputs(out, synthetic_outputs(pool))
    review = str(d / "review.json")
    port = free_port()
    env = {**os.environ, "ACTIVEAD_HOME": str(d / "home")}
    proc = subprocess.Popen([sys.executable, "-m", "marimo", "run", str(ROOT / "notebooks" / "review.py"), "--host",
                             "127.0.0.1", "--port", str(port), "--headless", "--no-token", "--no-sandbox", "--",
                             "--dataroot", root, "--version", version, "--outputs", out, "--review", review],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        from curation.cli.app_cmds import _wait_http

        url = f"http://127.0.0.1:{port}"
        _wait_http(url, proc, 90)
        yield url, review, pool, out, root, version
    finally:
        _stop(proc)


def _ranked(pool, out):
    from curation.outputs import load_outputs
    from curation.select import clip_scores

    return [str(c) for c in clip_scores(pool, load_outputs(out), pool.clip_ids).sort_values("rank").index]


def _decision(page, clip: str) -> dict[str, str] | None:
    return _rows(page, "activead-decisions").get(clip)


def test_review_decisions_persist_and_reach_the_exported_manifest(review_server, browser_context, tmp_path):
    url, review, pool, out, root, version = review_server
    ranked = _ranked(pool, out)
    page = browser_context.new_page()
    page.goto(url)
    page.wait_for_selector("table.activead-decisions", timeout=120_000)
    assert _until(lambda: ranked[0] in page.locator("h2", has_text="Decide clip").inner_text(), 30)

    page.get_by_role("button", name="approve", exact=True).click()  # the best-ranked clip
    got = _until(lambda: _decision(page, ranked[0]))
    assert got and got["decision"] == "approve" and got["reviewer"] == os.environ.get("USER", got["reviewer"])

    # then the next undecided clip comes up: a note, and the keyboard shortcut to reject it
    assert _until(lambda: ranked[1] in page.locator("h2", has_text="Decide clip").inner_text(), 30)
    note = page.locator("textarea").first
    note.fill("glare hides the cyclist")
    note.press("Tab")
    time.sleep(1.0)
    page.locator("h2", has_text="Decide clip").click()  # focus outside the note box
    page.keyboard.press("Control+Alt+r")
    got = _until(lambda: _decision(page, ranked[1]))
    assert got and got["decision"] == "reject" and got["note"] == "glare hides the cyclist"
    page.screenshot(path=str(ARTIFACTS / "review_decisions.png"), full_page=True)

    d = json.load(open(review))
    assert d["schema"] == "activead.review/v1" and d["pool"]["fingerprint"] == pool.fingerprint
    assert {c: v["decision"] for c, v in d["clips"].items()} == {ranked[0]: "approve", ranked[1]: "reject"}

    page.close()  # reopen: the decisions come back from the file
    page = browser_context.new_page()
    page.goto(url)
    page.wait_for_selector("table.activead-decisions tbody tr", timeout=120_000)
    shown = _until(lambda: _rows(page, "activead-decisions") if len(_rows(page, "activead-decisions")) == 2 else None)
    assert {c: r["decision"] for c, r in shown.items()} == {ranked[0]: "approve", ranked[1]: "reject"}
    assert shown[ranked[1]]["note"] == "glare hides the cyclist"

    # export with the review: the rejected clip left out, the approved one first, the review recorded
    m = str(tmp_path / "m.json")
    p = subprocess.run([sys.executable, str(ROOT / "notebooks" / "export_manifest.py"), "--dataroot", root,
                        "--version", version, "--strategy", "activead", "--outputs", out, "--n", "3", "--review",
                        review, "--out", m], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    man = json.load(open(m))
    ids = [r["id"] for r in man["selected"]]
    assert ids[0] == ranked[0] and ranked[1] not in ids and len(ids) == 3
    assert man["review"]["path"] == os.path.abspath(review) and len(man["review"]["sha256"]) == 64


def test_criteria_charts_have_four_distinct_x_domains_and_the_3d_view_a_legend(review_server, browser_context):
    url, _, pool, out, _, _ = review_server
    page = browser_context.new_page()
    page.goto(url)
    page.wait_for_selector("table.activead-decisions", timeout=120_000)

    def criteria_chart():
        for el in page.locator("marimo-vega").all():
            spec = json.loads(el.get_attribute("data-spec") or "{}")
            if "hconcat" in spec:
                return el, spec
        return None

    found = _until(criteria_chart, 60)
    assert found, "the criteria chart is not on the page"
    el, spec = found
    domains = [tuple(p["encoding"]["x"]["scale"]["domain"]) for p in spec["hconcat"]]
    titles = [p["encoding"]["x"]["title"] for p in spec["hconcat"]]
    assert titles == ["DE (m)", "SC", "AU", "score L"] and len(set(domains)) == 4
    from curation.outputs import load_outputs
    from curation.select import clip_scores

    s = clip_scores(pool, load_outputs(out), pool.clip_ids)
    for (lo, hi), c in zip(domains, ["DE", "SC", "AU", "score"], strict=True):
        assert lo == pytest.approx(s[c].min()) and hi == pytest.approx(s[c].max())
    el.scroll_into_view_if_needed()  # marimo draws outputs as they come into view
    assert _until(lambda: el.locator(".vega-embed canvas, .vega-embed svg").count() > 0, 60), "chart not drawn"

    def legend_text():
        legend = page.locator("ul.activead-legend")
        if not legend.count():
            return ""
        legend.first.scroll_into_view_if_needed()
        return " | ".join(legend.first.locator("li").all_inner_texts())

    texts = _until(legend_text, 60)
    for words in ("recorded trajectory", "plan of the recorded command", "other two commands", "vehicle",
                  "pedestrian", "cyclist", "detection score", "predicted modes", "SC or AU"):
        assert words in texts, f"legend lacks '{words}'"
    frame = _until(lambda: page.locator("iframe").count() > 0 and page.locator("iframe").first, 60)
    assert frame, "no embedded 3D view"
    frame.scroll_into_view_if_needed()
    viser = page.frame_locator("iframe").first  # the embedded viser view carries the same legend
    assert _until(lambda: viser.locator("ul.activead-legend").count() > 0, 60), "no legend in the 3D view"
    assert "recorded trajectory" in viser.locator("ul.activead-legend").inner_text()
    page.screenshot(path=str(ARTIFACTS / "review_legend.png"), full_page=True)


def test_more_like_this_shows_the_neighbours_and_one_click_queues_them(review_server, browser_context):
    from curation.outputs import load_outputs
    from curation.similar import similar_clips

    url, review, pool, out, _, _ = review_server
    page = browser_context.new_page()
    page.goto(url)
    page.wait_for_selector("table.activead-queue", timeout=120_000)
    heading = page.locator("h2", has_text="Decide clip")
    m = _until(lambda: re.search(r"Decide clip (\w+)", heading.inner_text()), 30)
    assert m, "no chosen clip"
    chosen = m.group(1)
    assert not _rows(page, "activead-queue") and "Review queue: 0 clips" in page.locator("h2", has_text="Review queue").inner_text()

    page.get_by_role("button", name="more like this", exact=True).click()
    want = similar_clips(pool, load_outputs(out), chosen, k=10, with_scores=False)
    shown = _until(lambda: _rows(page, "activead-similar"), 60)
    assert list(shown) == list(want.index)  # nearest first, the chosen clip itself left out
    for cid, r in shown.items():
        assert r["subset"] == want.at[cid, "subset"] and r["category"] == want.at[cid, "category"]
        assert r["similarity"] == f"{want.at[cid, 'similarity']:.3f}"  # rounded for display
        assert all(re.fullmatch(r"-?\d+\.\d{3}", r[c]) for c in ("DE", "SC", "AU", "score")), r
    page.screenshot(path=str(ARTIFACTS / "review_more_like_this.png"), full_page=True)

    page.get_by_role("button", name="add them to the review queue", exact=True).click()
    decided = set(json.load(open(review))["clips"]) if os.path.exists(review) else set()
    queue = [chosen, *[c for c in want.index if c not in decided]]  # the chosen clip even if decided
    got = _until(lambda: list(_rows(page, "activead-queue")) == queue and _rows(page, "activead-queue"), 60)
    assert got, f"queue {list(_rows(page, 'activead-queue'))}, expected {queue}"
    assert f"Review queue: {len(queue)} clips" in page.locator("h2", has_text="Review queue").inner_text()
    assert chosen in heading.inner_text()  # the clip under review stays; its neighbours come next
    page.get_by_role("button", name="defer", exact=True).click()  # decide it: the first neighbour comes up
    assert _until(lambda: queue[1] in heading.inner_text(), 60)
    assert _until(lambda: _rows(page, "activead-queue").get(chosen, {}).get("decision") == "defer", 30)
