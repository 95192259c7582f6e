"""``qmarl physics record|compare``: rounds recorded bit for bit, a changed controller named
by the round and the first tick at which it differs, bad recordings refused in one line."""

import json

import pytest

import factory3d
from factory3d.rounds.recording import RoundConfig
from qmarl.cli import main

SMALL = "lcd_factory:planar:3:2"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "rounds.json"
    data = factory3d.record_rounds(path, configs=[SMALL], seed=5)
    return path, data


def test_a_recording_holds_every_round_and_compares_identical(recording, capsys):
    path, data = recording
    rounds = data["configs"][SMALL]
    assert len(rounds) == 3  # the hand-made jam and two seeded rounds
    assert all(len(r["ticks"]) > 50 for r in rounds)
    assert set(rounds[0]["fields"]) >= {"travel_time", "distance", "sim_time", "stop_order"}
    assert json.loads(path.read_text()) == data
    assert main(["physics", "compare", str(path)]) == 0
    assert "3 rounds compared: all bit-identical" in capsys.readouterr().out


def test_a_changed_controller_is_named_by_round_and_first_tick(recording, monkeypatch, capsys):
    path, _ = recording
    # a controller whose yaw rates are a billionth larger: same routes, other bits
    import factory3d.fleet.controller as controller

    original = controller.steer

    def steer(*args):
        original(*args)
        omega = args[-1]
        omega *= 1.0 + 1e-9

    monkeypatch.setattr(controller, "steer", steer)
    total, problems = factory3d.compare_recording(path)
    assert total == 3 and problems
    assert any("controls differ from tick" in p for p in problems), problems
    assert main(["physics", "compare", str(path)]) == 1
    assert "differences" in capsys.readouterr().out


def test_bad_configs_and_recordings_get_one_line_errors(tmp_path, capsys):
    with pytest.raises(factory3d.ScenarioError, match="plan:drive:amrs:rounds"):
        RoundConfig.parse("lcd_factory:hover:6:2")
    with pytest.raises(factory3d.ScenarioError, match="must be integers"):
        RoundConfig.parse("lcd_factory:planar:six:2")
    assert main(["physics", "compare", str(tmp_path / "missing.json")]) == 2
    assert "no such recording" in capsys.readouterr().err
    (tmp_path / "junk.json").write_text("{not json")
    assert main(["physics", "compare", str(tmp_path / "junk.json")]) == 2
    assert "not a round recording" in capsys.readouterr().err
    keep = tmp_path / "keep.json"
    keep.write_text('{"kept": true}')
    assert main(["physics", "record", str(keep), "--configs", "lcd_factory:planar:x:1"]) == 2
    assert keep.read_text() == '{"kept": true}'  # nothing already written is lost
