"""The bad-input corpus: every malformed floor plan, config and checkpoint is refused by the CLI
with one line naming the file and what is wrong, a non-zero exit, no traceback, and the run
files already written are left untouched."""

import re
import shutil
from pathlib import Path

import pytest
from cli_helpers import tiny_train

from qmarl.cli import main

BAD = Path(__file__).parent / "data" / "bad"
CORPUS = sorted(BAD.iterdir())


def _expect(path: Path) -> str:
    first = path.read_text().splitlines()[0]
    return re.search(r"expect: (.*?)(?: -->)?$", first).group(1).strip()


def _run_cli(capsys, *args) -> tuple[int, str]:
    code = main(list(args))
    err = capsys.readouterr().err
    return code, err


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "good"
    assert main(tiny_train("comp2", str(out))) == 0
    return out


def test_the_corpus_is_big_enough():
    assert len(CORPUS) >= 25


@pytest.mark.parametrize("path", CORPUS, ids=lambda p: p.name)
def test_each_bad_input_is_refused_in_one_line(path, capsys, good_run, tmp_path):
    before = _files(good_run)
    if path.suffix == ".xml":
        code, err = _run_cli(capsys, "scenario", "check", str(path))
    else:
        code, err = _run_cli(
            capsys, "train", "--config", str(path), "--out", str(good_run), "--quiet"
        )
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert str(path) in lines[0] and _expect(path) in lines[0], lines[0]
    assert "Traceback" not in err
    assert _files(good_run) == before


def _copy(run: Path, tmp: Path, name: str) -> Path:
    dst = tmp / name
    shutil.copytree(run, dst)
    return dst


def test_bad_checkpoints_are_refused(capsys, good_run, tmp_path):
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
    capsys.readouterr()
    cases = [
        (("evaluate", str(truncated)), "unreadable checkpoint"),
        (("train", "--out", str(truncated), "--resume", "--quiet"), "unreadable checkpoint"),
        (
            ("train", "--out", str(other_scheme), "--resume", "--quiet"),
            "checkpoint of scheme 'comp3', this run is 'comp2'",
        ),
        (("train", "--out", str(other_size), "--resume", "--quiet"), "another scenario size"),
        (("evaluate", str(missing)), "checkpoint not found"),
        (("train", "--out", str(missing), "--resume", "--quiet"), "no checkpoint to resume from"),
    ]
    for args, message in cases:
        run_dir = Path(args[1] if args[0] == "evaluate" else args[2])
        before = _files(run_dir)
        code, err = _run_cli(capsys, *args)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and message in lines[0], (args, err)
        assert _files(run_dir) == before, args


def _files(folder):
    """Every file below ``folder`` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}
