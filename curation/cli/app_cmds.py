"""`activead app` (the marimo notebooks over a pool, on 127.0.0.1) and `activead view` (the viser
viewer of one clip)."""

from __future__ import annotations

import ipaddress
import json
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from curation.cli.app import app
from curation.cli.common import DataRoot, Split, Splits, Version, open_pool
from curation.errors import ActiveADError

Host = Annotated[str, typer.Option("--host", help="Address to serve on (loopback unless you mean otherwise; "
                                                  "any other address needs the token and draws a warning).")]
Port = Annotated[int | None, typer.Option("--port", help="Port to serve on, 1-65535; default: a free one.")]


class AddressError(ActiveADError):
    """A --host or --port that cannot be served on."""


_HOSTNAME = re.compile(r"(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?")


def check_host(host: str) -> list[str]:
    """The addresses ``host`` (an IP literal or a resolvable host name) stands for; an AddressError
    in one line otherwise (``999.1.1.1``, ``a b``, a name that does not resolve)."""
    text = str(host).strip()
    try:
        return [str(ipaddress.ip_address(text))]
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", text):
        raise AddressError(f"--host: '{host}' is not a valid IPv4 address")
    if ":" in text or not _HOSTNAME.fullmatch(text):
        raise AddressError(f"--host: '{host}' is neither an IP address nor a host name")
    try:
        infos = socket.getaddrinfo(text, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise AddressError(f"--host: '{host}' does not resolve ({e})") from None
    return sorted({i[4][0] for i in infos})


def check_port(port: int | None) -> int | None:
    if port is not None and not 1 <= port <= 65535:
        raise AddressError(f"--port: {port} is not a port number (1-65535)")
    return port


def serve_address(host: str, port: int | None) -> tuple[bool, int]:
    """Check ``--host`` and ``--port`` before anything starts: (host is loopback, a port that this
    process could bind on host right now: ``port``, or a free one when None). AddressError otherwise."""
    check_port(port)
    addrs = check_host(host)
    loopback = all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs)
    fam = socket.AF_INET6 if ":" in addrs[0] else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((addrs[0], port or 0))
        except OSError as e:
            raise AddressError(f"--host/--port: cannot serve on {host}:{port or 'any'} "
                               f"({e.strerror or type(e).__name__})") from None
        return loopback, int(sock.getsockname()[1])

HOME = "home.py"  # the page `activead app` opens on
NOTEBOOKS = (HOME, "ego_diversity.py", "review.py", "export_manifest.py", "benchmark.py")


def notebooks_dir() -> Path:
    """The app's notebooks, shipped as package data in ``curation/notebooks`` (in a source checkout a
    link to the repository's notebooks/), so that an installed wheel serves them too."""
    import curation

    d = Path(curation.__file__).resolve().parent / "notebooks"
    if not all((d / n).exists() for n in NOTEBOOKS):
        raise ActiveADError(f"{d}: the notebooks ({', '.join(NOTEBOOKS)}) are not there; "
                            "reinstall activead (they ship inside the package)")
    return d


def _resolve_clip(pool, clip: str) -> str:
    if clip in pool.clips.index:
        return clip
    hit = pool.clips.index[pool.clips["scene_name"] == clip]
    if len(hit) == 1:
        return str(hit[0])
    raise ActiveADError(f"{pool.source.dataroot}: field 'clip': '{clip}' is neither a clip id nor a scene name "
                        f"of this pool ({len(pool)} clips, e.g. {pool.clip_ids[0]})")


@app.command("view")
def view(clip: Annotated[str, typer.Option("--clip", help="Clip id (scene token) or scene name.")],
         outputs: Annotated[str | None, typer.Option("--outputs", help="PlannerOutputs .npz to draw (plans, agents).")] = None,
         labels: Annotated[bool, typer.Option("--labels/--no-labels", help="Draw the clip's label boxes (reveals them through the Oracle).")] = False,
         dataroot: DataRoot = None, version: Version = None, splits: Splits = None, split: Split = None,
         host: Host = "127.0.0.1", port: Port = None,
         seconds: Annotated[float, typer.Option("--seconds", min=0.0, max=1e7, help="Stop after this many seconds (0: until Ctrl-C).")] = 0.0):
    """Open the 3D viewer of one clip (viser): ego, recorded and planned trajectories, agents, LiDAR."""
    from curation.viz.scene3d import ClipViewer

    local, _ = serve_address(host, port)
    if not local:
        typer.echo(f"activead view: warning: serving on {host}, beyond this machine; the viewer has no "
                   "authentication: anyone who can reach it sees the clip", err=True)
    pool = open_pool(dataroot, version, splits, split)
    cid = _resolve_clip(pool, clip)
    outs = None
    if outputs:
        from curation.outputs import load_outputs

        outs = load_outputs(outputs)
    lab = None
    if labels:
        from curation.oracle import Oracle

        oracle = Oracle(pool)
        oracle.reveal([cid])
        lab = oracle.labels([cid])
    viewer = ClipViewer(pool, cid, outputs=outs, labels=lab, host=host, port=port)
    typer.echo(f"viewing clip {cid} ({pool.clips.loc[cid, 'scene_name']}, {viewer.n_frames} key frames) "
               f"at {viewer.url}  (Ctrl-C to stop)")
    try:
        t_end = time.monotonic() + seconds if seconds > 0 else None
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()


@app.command("app")
def run_app(dataroot: DataRoot = None, version: Version = None, splits: Splits = None, split: Split = None,
            host: Host = "127.0.0.1", port: Port = None,
            token: Annotated[bool, typer.Option("--token/--no-token", help="Require the random access token the "
                                                "printed URL carries (default); --no-token only on a loopback --host.")] = True,
            exports: Annotated[str | None, typer.Option("--exports", help="Folder the notebooks write manifests "
                                                        "under (default: $ACTIVEAD_HOME/exports).")] = None,
            allow_write_anywhere: Annotated[bool, typer.Option("--allow-write-anywhere", help="Let the notebooks "
                                                               "write any path, not only under --exports.")] = False,
            planner: Annotated[str, typer.Option("--planner", help="Planner of the first round.")] = "lidar-bev",
            train: Annotated[bool, typer.Option("--train/--no-train", help="Train the first round (cached) so review.py has outputs.")] = True,
            fraction: Annotated[float, typer.Option("--fraction", help="First-round budget as a fraction of the train clips.")] = 0.1,
            gamma: Annotated[float, typer.Option("--gamma", help="γ of the first round's Ego-Diversity.")] = 0.5,
            seed: Annotated[int, typer.Option("--seed", help="Seed of the first round.")] = 0,
            results: Annotated[str | None, typer.Option("--results", help="Bench results.parquet for benchmark.py.")] = None,
            check: Annotated[bool, typer.Option("--check", help="Prepare everything, start the server, check it answers, stop.")] = False):
    """Run the curation app: the marimo notebooks against a pool (default: the embedded one, built on
    first use), with the first planner round trained and cached for the review notebook. Only its
    user drives it: a random token in the printed URL, writes under the exports folder."""
    from curation import api, workspace
    from curation.pool.default import activead_home
    from curation.viz import exports as ex
    from curation.viz import notebook as nb

    local, free = serve_address(host, port)
    if not local and not token:
        raise AddressError(f"--host: '{host}' is not a loopback address; serving beyond this machine needs the "
                           "token (drop --no-token)")
    t0 = time.monotonic()
    nbdir = notebooks_dir()
    export_dir = os.path.abspath(os.path.expanduser(exports or workspace.exports_dir()))
    typer.echo("activead app: opening the pool ...", err=True)
    pool = open_pool(dataroot, version, splits, split)
    if split is None and "train" in set(pool.clips["split"].dropna()):
        split = "train"  # active learning runs over the train split; val/test stay held out
        pool = pool.split(split)
    src = pool.source
    typer.echo(f"activead app: pool {src.dataroot} ({src.version}): {len(pool)} clips "
               f"[{time.monotonic() - t0:.1f} s]", err=True)
    args = ["--dataroot", src.dataroot, "--version", src.version]
    if splits:
        args += ["--splits", splits]
    if split:
        args += ["--split", split]
    if train:
        cache = os.path.join(str(activead_home()), "app", "rounds")
        manifest_path, outputs_path = api.first_round(pool, cache, fraction=fraction, gamma=gamma, planner=planner,
                                                     seed=seed, progress=True)
        args += ["--outputs", outputs_path, "--labeled", manifest_path]
        typer.echo(f"activead app: first round ready: {outputs_path} [{time.monotonic() - t0:.1f} s]", err=True)
    if results:
        args += ["--results", os.path.abspath(results)]
    port = port or free
    from curation.viz.app_server import PREWARM_ENV

    env = {**os.environ, nb.SHARED_ARGS_ENV: "1", workspace.EXPORTS_ENV: export_dir,
           ex.ANYWHERE_ENV: "1" if allow_write_anywhere else "",
           PREWARM_ENV: json.dumps({"dataroot": src.dataroot, "version": src.version, "splits": splits,
                                    "split": split})}  # the server reads the pool while it starts
    secret = secrets.token_urlsafe(24) if token else ""
    auth = ["--token", "--token-password-file", "-"] if token else ["--no-token"]  # the token on stdin, not in ps
    cmd = [sys.executable, "-m", "curation.viz.app_server", "-q", "run", str(nbdir), "--host", host, "--port", str(port),
           "--headless", *auth, "--no-sandbox", "--", *args]
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{port}/?file={HOME}" + (f"&access_token={secret}" if token else "")
    if not local:
        typer.echo(f"activead app: warning: serving on {host}, reachable beyond this machine; anyone holding "
                   "the URL with its token can drive the app and write under the exports folder", err=True)
    typer.echo(f"activead app: notebooks write under {export_dir}"
               + ("" if not allow_write_anywhere else " (or anywhere: --allow-write-anywhere)"), err=True)
    with _ChildGuard() as stop:
        proc = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, start_new_session=True,
                                preexec_fn=_die_with_parent)
        stop.proc = proc
        if token:
            proc.stdin.write((secret + "\n").encode())
        proc.stdin.close()
        _wait_http(url, proc, timeout=300)  # a loaded machine starts marimo slowly
        typer.echo(f"activead app: ready at {url}  [{time.monotonic() - t0:.1f} s]  (Ctrl-C to stop)")
        if check:
            return
        _wait_for_signals(proc)
    if stop.signum not in (None, signal.SIGINT):
        raise typer.Exit(128 + stop.signum)


class _ChildGuard:
    """Stops the marimo child (its whole process group) when the block ends: normally, on Ctrl-C, on
    SIGTERM or SIGHUP, or on an error. ``signum`` is the signal that ended it, if any."""

    def __init__(self):
        self.proc: subprocess.Popen | None = None
        self.signum: int | None = None
        self._old: dict = {}

    def _on_signal(self, signum, frame):
        self.signum = signum
        raise KeyboardInterrupt

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            old = signal.getsignal(s)
            if s == signal.SIGHUP and old == signal.SIG_IGN:  # under nohup: keep serving
                continue
            self._old[s] = signal.signal(s, self._on_signal)  # SIGINT too: a shell's `cmd &` ignores it
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            if self.proc is not None:
                stop_process_group(self.proc)
        finally:
            for s, h in self._old.items():
                signal.signal(s, h)
        if exc_type is KeyboardInterrupt:
            self.signum = self.signum or signal.SIGINT
            return True
        return False



def _wait_for_signals(proc: subprocess.Popen, poll_s: float = 0.5) -> None:
    """Wait for ``proc`` without blocking in one long waitpid: the kernel may hand a SIGTERM to any of
    this process's threads (pyarrow's, BLAS's), and then a main thread asleep in waitpid is never
    interrupted and Python never runs the handler. Returning to Python every ``poll_s`` s runs it."""
    while proc.poll() is None:
        try:
            proc.wait(timeout=poll_s)
        except subprocess.TimeoutExpired:
            pass


def stop_process_group(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    """SIGTERM to the child's process group (it leads one), SIGKILL after ``timeout`` s; reaped."""
    for sig, wait in ((signal.SIGTERM, timeout), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue
    try:  # what the group leader left behind (kernels, workers)
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when `activead app` dies, even by SIGKILL (Linux prctl)."""
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def _wait_http(url: str, proc: subprocess.Popen, timeout: float) -> None:
    import urllib.request

    shown = url.split("?")[0]  # errors never print the token
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise ActiveADError(f"marimo exited with status {proc.returncode} before serving {shown}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise ActiveADError(f"marimo did not answer at {shown} within {timeout:g} s")
