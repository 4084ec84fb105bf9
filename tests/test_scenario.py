"""Scenario files: bundled ones load; malformed files give one-line errors naming the fault."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from icmplan.errors import InputError
from icmplan.scenario import load_scenario

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"
BUNDLED = sorted(PROBLEMS.glob("*.toml")) + sorted(PROBLEMS.glob("*.csv"))


@pytest.mark.parametrize("path", BUNDLED, ids=lambda p: p.name)
def test_bundled_scenarios_load(path: Path) -> None:
    s = load_scenario(path)
    assert s.name
    if s.is_pose_task:
        assert s.poses is not None
        return
    t, cmd = s.sample(0.02)
    assert t.shape == (round(s.duration / 0.02),)
    assert cmd.shape == (len(t), 3)
    assert np.all(np.isfinite(cmd))


def test_hold_and_linear_interpolation(tmp_path: Path) -> None:
    f = tmp_path / "a.toml"
    f.write_text(
        'duration = 2.0\n[commands]\ninterp = "hold"\npoints = [[0, 0, 0, 0], [1, 1, 0, 0]]\n'
    )
    s = load_scenario(f)
    assert s.command_at(0.99)[0] == 0.0 and s.command_at(1.0)[0] == 1.0
    f.write_text("duration = 2.0\n[commands]\npoints = [[0, 0, 0, 0], [1, 1, 0, 0]]\n")
    assert load_scenario(f).command_at(0.25)[0] == pytest.approx(0.25)


def test_sine_and_noise_are_added(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(
        "duration = 4.0\n[commands]\npoints = [[0, 0.2, 0, 0]]\n"
        '[[commands.sine]]\nchannel = "omega"\namplitude = 0.5\nperiod = 4.0\n'
    )
    s = load_scenario(f)
    assert s.command_at(1.0) == pytest.approx([0.2, 0.0, 0.5])
    f.write_text(
        "duration = 1.0\n[commands]\npoints = [[0, 0, 0, 0]]\n"
        "[commands.noise]\nstd = [0.1, 0, 0]\nseed = 3\n"
    )
    _, a = load_scenario(f).sample(0.02)
    _, b = load_scenario(f).sample(0.02)
    assert np.array_equal(a, b)  # seeded: every controller sees the same command
    assert a[:, 0].std() > 0.05 and np.all(a[:, 1:] == 0)


def test_csv_is_held_between_samples(tmp_path: Path) -> None:
    f = tmp_path / "c.csv"
    f.write_text("t,vx,vy,omega\n0,0.1,0,0\n0.5,0.2,0,0.3\n1.0,0,0,0\n")
    s = load_scenario(f)
    assert s.duration == 1.0
    t, cmd = s.sample(0.1)
    assert len(t) == 10
    assert cmd[4] == pytest.approx([0.1, 0, 0]) and cmd[5] == pytest.approx([0.2, 0, 0.3])


CSV_BAD = {
    "header": ("t,vx,vy\n0,0,0\n", ":1: header"),
    "nan": ("t,vx,vy,omega\n0,0,0,0\n1,nan,0,0\n", ":3: value is NaN"),
    "inf": ("t,vx,vy,omega\n0,0,0,0\n1,0,inf,0\n", ":3: value is NaN or infinite"),
    "text": ("t,vx,vy,omega\n0,0,0,0\n1,a,0,0\n", ":3: not a number"),
    "short": ("t,vx,vy,omega\n0,0,0,0\n1,0,0\n", ":3: expected 4 values"),
    "unsorted": ("t,vx,vy,omega\n0,0,0,0\n2,0,0,0\n1,0,0,0\n", ":4: unsorted time"),
    "duplicate": ("t,vx,vy,omega\n0,0,0,0\n1,0,0,0\n1,0,0,0\n", ":4: duplicate time"),
    "one_row": ("t,vx,vy,omega\n0,0,0,0\n", "at least two"),
}


@pytest.mark.parametrize("case", sorted(CSV_BAD))
def test_bad_csv(tmp_path: Path, case: str) -> None:
    text, expected = CSV_BAD[case]
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(InputError) as err:
        load_scenario(f)
    msg = str(err.value)
    assert expected in msg and str(f) in msg and "\n" not in msg


TOML_BAD = {
    "malformed": ("duration = = 1", "malformed TOML"),
    "unknown_top": ("duration = 1\nspeed = 2\n[commands]\n", "unknown key 'speed'"),
    "unknown_cmd": ("duration = 1\n[commands]\nfoo = 1\n", "unknown key 'foo'"),
    "nan": ("duration = 1\n[commands]\npoints = [[0, nan, 0, 0]]\n", "points[0][1] is NaN"),
    "inf_duration": ("duration = inf\n[commands]\n", "duration is NaN or infinite"),
    "neg_duration": ("duration = -1\n[commands]\n", "duration must be positive"),
    "unsorted": ("[commands]\npoints = [[0,0,0,0],[2,0,0,0],[1,0,0,0]]\n", "points[2]: unsorted"),
    "duplicate": ("[commands]\npoints = [[0,0,0,0],[1,0,0,0],[1,0,0,0]]\n", "duplicate time"),
    "interp": ('duration = 1\n[commands]\ninterp = "cubic"\n', "interp must be"),
    "channel": (
        'duration = 1\n[commands]\n[[commands.sine]]\nchannel = "vz"\namplitude=1\nperiod=1\n',
        "channel must be one of",
    ),
    "both": ("duration = 1\n[commands]\n[poses]\nstart=[0,0,0]\ngoal=[1,0,0]\n", "exactly one"),
    "neither": ("duration = 1\n", "exactly one"),
    "pose_missing": ("[poses]\nstart = [0, 0, 0]\n", "missing key 'goal'"),
    "pose_short": ("[poses]\nstart = [0, 0]\ngoal = [1, 0, 0]\n", "poses.start must be a list"),
    "goal_in_obstacle": (
        "[poses]\nstart = [0, 0, 0]\ngoal = [1, 0, 0]\nobstacles = [{ circle = [1, 0, 0.3] }]\n",
        "poses.goal lies inside obstacles[0]",
    ),
    "bad_box": (
        "[poses]\nstart = [0, 0, 0]\ngoal = [3, 0, 0]\nobstacles = [{ box = [2, 2, 1, 1] }]\n",
        "box must be",
    ),
}


@pytest.mark.parametrize("case", sorted(TOML_BAD))
def test_bad_toml(tmp_path: Path, case: str) -> None:
    text, expected = TOML_BAD[case]
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError) as err:
        load_scenario(f)
    msg = str(err.value)
    assert expected in msg and str(f) in msg and "\n" not in msg


def test_missing_and_wrong_suffix(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.toml")
    f = tmp_path / "a.json"
    f.write_text("{}")
    with pytest.raises(InputError, match=r"\.toml or \.csv"):
        load_scenario(f)
