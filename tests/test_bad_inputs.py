"""The bad-input corpus: every malformed floor plan, config and checkpoint is refused by the CLI
with one line naming the file and what is wrong, a non-zero exit, no traceback, and the run
files already written are left untouched. The whole output is that one line on stderr: it is
captured at the file-descriptor level in a fresh process (no pytest log capture), so library
warnings (absl, MuJoCo's C printf, Python warnings) count too."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import tiny_train

from qmarl.cli import main

BAD = Path(__file__).parent / "data" / "bad"
CORPUS = sorted(BAD.iterdir())

# Runs each command line of stdin's JSON through the CLI in this fresh process, with fds 1 and 2
# redirected to files; prints [exit code, stdout, stderr, files below the run folder changed].
DRIVER = r"""
import ctypes, hashlib, json, os, sys, tempfile, warnings
from pathlib import Path
warnings.simplefilter("always")
from qmarl.cli import main
libc = ctypes.CDLL(None)
def snapshot(folder):
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in Path(folder).rglob("*") if p.is_file()}
real_stdout, results = os.dup(1), []
for argv, folder in json.loads(sys.stdin.read()):
    before = snapshot(folder)
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        saved = os.dup(1), os.dup(2)
        os.dup2(out.fileno(), 1), os.dup2(err.fileno(), 2)
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
        finally:
            sys.stdout.flush(), sys.stderr.flush(), libc.fflush(None)
            os.dup2(saved[0], 1), os.dup2(saved[1], 2)
        out.seek(0), err.seek(0)
        results.append([code, out.read().decode(), err.read().decode(), snapshot(folder) != before])
os.write(real_stdout, json.dumps(results).encode())
"""


def _expect(path: Path) -> str:
    first = path.read_text().splitlines()[0]
    return re.search(r"expect: (.*?)(?: -->)?$", first).group(1).strip()


def _run_cli(capfd, *args) -> tuple[int, str]:
    capfd.readouterr()
    code = main(list(args))
    err = capfd.readouterr().err
    return code, err


def _one_line(err: str) -> str:
    """The single line of a whole stderr (nothing before or after it)."""
    lines = err.splitlines()
    assert len(lines) == 1 and err.endswith("\n"), err
    return lines[0]


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "good"
    assert main(tiny_train("comp2", str(out))) == 0
    return out


def _argv(path: Path, run: Path) -> list[str]:
    if path.suffix == ".xml":
        return ["scenario", "check", str(path)]
    return ["train", "--config", str(path), "--out", str(run), "--quiet"]


@pytest.fixture(scope="module")
def corpus_outputs(good_run) -> dict:
    """Exit code, stdout, stderr and whether the run changed, of every case, in one process."""
    cases = [[_argv(p, good_run), str(good_run)] for p in CORPUS]
    r = subprocess.run(
        [sys.executable, "-c", DRIVER],
        input=json.dumps(cases),
        capture_output=True,
        text=True,
        timeout=600,
        cwd=Path(__file__).parent.parent,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return {p.name: out for p, out in zip(CORPUS, json.loads(r.stdout), strict=True)}


def test_the_corpus_is_big_enough():
    assert len(CORPUS) >= 25


@pytest.mark.parametrize("path", CORPUS, ids=lambda p: p.name)
def test_each_bad_input_is_refused_in_one_line(path, corpus_outputs):
    code, out, err, touched = corpus_outputs[path.name]
    line = _one_line(err)
    assert code == 2 and out == "", (code, out)
    assert str(path) in line and _expect(path) in line, line
    assert not touched, "the run files already written were changed"


def _copy(run: Path, tmp: Path, name: str) -> Path:
    dst = tmp / name
    shutil.copytree(run, dst)
    return dst


def test_bad_checkpoints_are_refused(capfd, good_run, tmp_path):
    truncated = _copy(good_run, tmp_path, "truncated")
    data = (truncated / "checkpoint.pt").read_bytes()
    (truncated / "checkpoint.pt").write_bytes(data[: len(data) // 3])
    other_scheme = _copy(good_run, tmp_path, "other_scheme")
    assert main(tiny_train("comp3", str(tmp_path / "c3"))) == 0
    shutil.copy(tmp_path / "c3" / "checkpoint.pt", other_scheme / "checkpoint.pt")
    other_size = _copy(good_run, tmp_path, "other_size")
    assert (
        main(
            tiny_train(
                "comp2", str(tmp_path / "xl"), "--scenario", "lcd_factory_xl", "--n-amrs", "4"
            )
        )
        == 0
    )
    shutil.copy(tmp_path / "xl" / "checkpoint.pt", other_size / "checkpoint.pt")
    missing = _copy(good_run, tmp_path, "missing")
    (missing / "checkpoint.pt").unlink()
    cases = [
        (("evaluate", str(truncated)), "unreadable checkpoint"),
        (("train", "--out", str(truncated), "--resume", "--quiet"), "unreadable checkpoint"),
        (
            ("train", "--out", str(other_scheme), "--resume", "--quiet"),
            "checkpoint of scheme 'comp3', this run is 'comp2'",
        ),
        (("train", "--out", str(other_size), "--resume", "--quiet"), "another scenario size"),
        (("evaluate", str(missing)), "checkpoint not found"),
    ]
    for args, message in cases:
        run_dir = Path(args[1] if args[0] == "evaluate" else args[2])
        before = _files(run_dir)
        code, err = _run_cli(capfd, *args)
        assert code == 2 and message in _one_line(err), (args, err)
        assert _files(run_dir) == before, args


def _files(folder):
    """Every file below ``folder`` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}
