"""Usage errors print as one line on stderr, exit 2: the option and the value they name, no box."""

import sys

import pytest

from curation.cli import main

CASES = [
    (["bench", "--out", "x", "--epochs", "0"], ["activead bench: error:", "'--epochs'", "greater than or equal to 1"]),
    (["bench"], ["activead bench: error:", "Missing option '--out'"]),
    (["loop", "--nope"], ["activead loop: error:", "No such option: --nope"]),
    (["nosuch"], ["activead: error:", "No such command 'nosuch'"]),
    # an empty --out names the current folder: `manifest export --out ''` used to replace it
    *[(cmd + ["--out", ""], ["error:", "'--out'", "an empty path names the current folder"]) for cmd in (
        ["manifest", "export", "m.json"], ["loop"], ["curate"], ["bench"], ["select", "random", "--n", "3"],
        ["train", "--planner", "ego-mlp", "--all"], ["pool", "build-sim"], ["import-vad", "--results", "r", "--infos", "i"])],
    (["select", "random", "--n", "3", "--seed", "-1", "--out", "m.json"], ["'--seed'", "greater than or equal to 0"]),
    (["loop", "--out", "r", "--seed", "4294967296"], ["'--seed'", "less than or equal to 4294967295"]),
    (["import-vad", "--results", "r", "--infos", "i", "--out", "o.npz", "--score-min", "nan"], ["'--score-min'"]),
    (["view", "--seconds", "nan"], ["'--seconds'"]),   # used to serve forever
    (["view", "--seconds", "-1"], ["'--seconds'", "greater than or equal to 0"]),
]


def _run(args, monkeypatch, capsys) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["activead", *args])
    with pytest.raises(SystemExit) as e:
        main()
        raise SystemExit(0)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


@pytest.mark.parametrize(("args", "wanted"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_a_usage_error_is_one_line(args, wanted, monkeypatch, capsys):
    code, _, err = _run(args, monkeypatch, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert all(w in lines[0] for w in wanted) and "╭" not in err and "Traceback" not in err, lines[0]


def test_help_still_prints_and_exits_0(monkeypatch, capsys):
    code, out, _ = _run(["bench", "--help"], monkeypatch, capsys)
    assert code == 0 and "--budget-unit" in out
    from curation.benchmark import PRESETS

    assert all(name in out for name in PRESETS), out  # --preset's help names every preset
