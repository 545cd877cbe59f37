"""`activead app` is driven only by its user: the token, the exports folder, and no orphaned server.

The real command is started here on a small test pool (``--no-train``) and driven with Debian's
Chromium through Playwright and with plain HTTP; signals are sent to it as a service manager would.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from tests.builder import VERSION, build_dataset
from tests.procs import alive, children

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
ACTIVEAD = str(Path(sys.executable).parent / "activead")


@pytest.fixture(scope="module")
def pool_root(tmp_path_factory):
    r = str(tmp_path_factory.mktemp("app-pool"))
    build_dataset(r, extra_scenes=12)
    return r


class App:
    """A running `activead app --no-train`: its process, URL with token, base URL and exports folder."""

    def __init__(self, pool_root: str, tmp: Path, *extra: str):
        self.home, self.exports = tmp / "home", tmp / "exports"
        env = {**os.environ, "ACTIVEAD_HOME": str(self.home), "ACTIVEAD_TORCH_THREADS": "1"}
        self.proc = subprocess.Popen([ACTIVEAD, "app", "--no-train", "--dataroot", pool_root, "--version", VERSION,
                                      "--exports", str(self.exports), *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp)
        watchdog = threading.Timer(400, self.proc.kill)  # a hung start fails the test instead of the suite
        watchdog.start()
        try:
            line = ""
            while "ready at" not in line:
                line = self.proc.stdout.readline()
                if not line:
                    raise AssertionError(f"activead app ended ({self.proc.wait()}) before serving:\n{self.proc.stderr.read()}")
        finally:
            watchdog.cancel()
        self.url = line.split("ready at ")[1].split()[0]
        self.base = self.url.split("?")[0].rstrip("/")

    def children(self) -> list[int]:
        return sorted(children(self.proc.pid))

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def running_app(pool_root, tmp_path_factory):
    """One app for the HTTP and browser checks (a marimo start is slow on a loaded machine)."""
    app = App(pool_root, tmp_path_factory.mktemp("app"))
    try:
        yield app
    finally:
        app.stop()


def _status(url: str, headers: dict | None = None) -> tuple[int, str]:
    """(status, Location) of one request, redirects not followed."""
    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *a, **k):
            return None

    opener = urllib.request.build_opener(NoRedirect)
    try:
        with opener.open(urllib.request.Request(url, headers=headers or {}), timeout=10) as r:
            return r.status, r.headers.get("location", "")
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("location", "")


def test_the_printed_url_carries_the_token_and_nothing_is_served_without_it(running_app):
    app = running_app
    assert "access_token=" in app.url and app.url.startswith("http://127.0.0.1:")
    token = app.url.split("access_token=")[1].split("&")[0]
    assert len(token) >= 24
    for path in ("/", "/?file=export_manifest.py", "/?file=home.py"):
        code, where = _status(app.base + path)
        assert code in (303, 307) and where.startswith("/auth/login"), (path, code, where)
    assert _status(app.base + "/api/status")[0] == 401
    assert _status(app.base + "/", {"Authorization": "Bearer wrong"})[0] == 303
    assert _status(app.base + "/", {"Authorization": f"Bearer {token}"})[0] == 200
    assert _status(app.base + f"/?access_token={token}")[0] in (200, 303)
    # the token is not on any command line (`ps` shows the server's arguments to every local user)
    for pid in app.children():
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            assert token.encode() not in f.read()


@pytest.mark.browser
def test_browser_without_the_token_is_refused_with_it_served_and_writes_stay_in_exports(running_app):
    from tests.integration.test_browser import CHROMIUM, CHROMIUM_ARGS

    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} not found: install it with `apt-get install -y chromium`")
    from playwright.sync_api import sync_playwright

    app = running_app
    tmp_path = app.home.parent
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            stranger = browser.new_page()
            stranger.goto(app.base + "/?file=export_manifest.py", timeout=300_000)
            assert "/auth/login" in stranger.url
            assert stranger.locator("input[type=password]").count() == 1
            assert "write manifest" not in stranger.content()

            user = browser.new_page()
            user.goto(app.url, timeout=300_000)
            assert "/auth/login" not in user.url
            user.goto(app.base + "/?file=export_manifest.py", timeout=300_000)  # the cookie opens every notebook
            box = user.get_by_role("textbox", name="write to (under the exports folder)")
            box.wait_for(timeout=300_000)
            button = user.get_by_role("button", name="write manifest")

            box.fill("../escape.json")
            box.press("Enter")
            button.click()
            user.get_by_text("outside the exports folder").first.wait_for(timeout=180_000)
            assert not (tmp_path / "escape.json").exists() and not (tmp_path / "escape.csv").exists()

            box.fill("round0/m.json")
            box.press("Enter")
            button.click()
            target = app.exports / "round0" / "m.json"
            deadline = time.monotonic() + 180
            while not target.exists() and time.monotonic() < deadline:
                time.sleep(0.5)
            assert target.exists() and (app.exports / "round0" / "m.csv").exists()
        finally:
            browser.close()
    leaked = [p for p in tmp_path.rglob("*.json") if app.exports not in p.parents and app.home not in p.parents]
    assert leaked == []


@pytest.mark.parametrize("sig,host", [(signal.SIGTERM, "0.0.0.0"), (signal.SIGINT, "127.0.0.1")],
                         ids=["SIGTERM-foreign-host", "SIGINT"])
def test_a_signal_to_the_app_stops_the_marimo_child(pool_root, tmp_path, sig, host):
    app = App(pool_root, tmp_path, "--host", host)
    try:
        assert "access_token=" in app.url  # a foreign host is served with the token only
        kids = app.children()
        assert kids and all(alive(k) for k in kids)
        app.proc.send_signal(sig)
        code = app.proc.wait(timeout=60)
        assert code == (0 if sig == signal.SIGINT else 128 + sig)
        deadline = time.monotonic() + 10
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(alive(k) for k in kids), "the marimo server outlived activead app"
        with pytest.raises(OSError):
            urllib.request.urlopen(app.base + "/", timeout=3)
        warned = "warning: serving on 0.0.0.0, reachable beyond this machine" in app.proc.stderr.read()
        assert warned == (host == "0.0.0.0")
    finally:
        app.stop()


_TGKILL = {"x86_64": 234, "aarch64": 131}  # the syscall number of tgkill(2)


def test_a_sigterm_that_lands_on_another_thread_still_stops_the_app(pool_root, tmp_path):
    """The kernel may give a process-directed SIGTERM to any thread that does not block it (the app
    has pyarrow's and BLAS's); the app must still run its handler, not sleep on in waitpid."""
    import ctypes
    import platform
    nr = _TGKILL.get(platform.machine())
    if nr is None:
        pytest.skip(f"tgkill's syscall number is not known here ({platform.machine()})")
    app = App(pool_root, tmp_path)
    kids = app.children()
    try:
        tids = []
        for t in sorted(int(x) for x in os.listdir(f"/proc/{app.proc.pid}/task")):
            with open(f"/proc/{app.proc.pid}/task/{t}/status") as f:
                blocked = int(next(x for x in f if x.startswith("SigBlk:")).split()[1], 16)
            if t != app.proc.pid and not blocked & (1 << (signal.SIGTERM - 1)):
                tids.append(t)
        if not tids:
            pytest.skip("every other thread of the app blocks SIGTERM")
        assert ctypes.CDLL(None, use_errno=True).syscall(nr, app.proc.pid, tids[0], signal.SIGTERM) == 0
        assert app.proc.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 10
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(alive(k) for k in kids), "the marimo server outlived activead app"
    finally:
        app.stop()


def test_sigkill_of_the_app_takes_the_child_down(pool_root, tmp_path):
    app = App(pool_root, tmp_path)
    kids = app.children()
    try:
        app.proc.kill()
        app.proc.wait(timeout=10)
        deadline = time.monotonic() + 20
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(alive(k) for k in kids), "the marimo server was orphaned (no PR_SET_PDEATHSIG?)"
    finally:
        for k in kids:
            if alive(k):
                os.kill(k, signal.SIGKILL)
