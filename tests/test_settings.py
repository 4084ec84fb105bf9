"""Settings of the Care-O-bot and greedy controllers validate their fields (issue 14.5): a bad
value is a one-line InputError naming the field, from Python, ``make_controller`` and a sweep
file on the command line (exit 2)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from icmplan import Platform
from icmplan.controllers import make_controller
from icmplan.controllers.base import setting_number
from icmplan.controllers.cob import CobSettings
from icmplan.controllers.greedy import GreedySettings
from icmplan.errors import InputError

COB = Platform.care_o_bot_3()
STEP90 = Path(__file__).resolve().parents[1] / "problems" / "step90.toml"


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("spring", -1.0),
        ("damp", math.nan),
        ("virt_mass", 0.0),
        ("virt_mass", -0.1),
        ("w_measured", math.inf),
        ("w_last_target", "0.4"),
        ("spring", True),
        ("damp", None),
    ],
)
def test_bad_cob_settings_name_the_field(field: str, value: Any) -> None:
    with pytest.raises(InputError, match=f"'{field}'") as info:
        CobSettings(**{field: value})
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("value", [0.0, -0.5, 1.5, math.nan, "1", None, False])
def test_bad_greedy_settings_name_the_field(value: Any) -> None:
    with pytest.raises(InputError, match="'steer_rate_scale'") as info:
        GreedySettings(steer_rate_scale=value)
    assert "\n" not in str(info.value)


def test_good_settings_are_kept_as_floats() -> None:
    c = CobSettings(spring=20, damp=0, virt_mass=0.2, w_measured=1, w_last_target=0)
    assert (c.spring, c.damp, c.virt_mass, c.w_measured, c.w_last_target) == (20, 0, 0.2, 1, 0)
    assert all(isinstance(v, float) for v in vars(c).values())
    assert CobSettings() == CobSettings(15.0, 2.75, 0.1, 0.6, 0.4)
    assert GreedySettings(steer_rate_scale=1).steer_rate_scale == 1.0
    assert GreedySettings(steer_rate_scale=0.25).steer_rate_scale == 0.25


def test_make_controller_passes_the_error_on() -> None:
    with pytest.raises(InputError, match="'virt_mass'"):
        make_controller("cob", COB, virt_mass=0)
    with pytest.raises(InputError, match="'steer_rate_scale'"):
        make_controller("greedy", COB, steer_rate_scale=2.0)


def test_setting_number_bounds() -> None:
    assert setting_number("x", 0) == 0.0
    assert setting_number("x", None, allow_none=True) is None
    assert setting_number("x", 1.0, positive=True, maximum=1.0) == 1.0
    with pytest.raises(InputError, match="'x' must be at most 1"):
        setting_number("x", 1.0 + 1e-12, maximum=1.0)
    with pytest.raises(InputError, match="'x' must be positive"):
        setting_number("x", 0.0, positive=True)
    with pytest.raises(InputError, match="'x' must be non-negative"):
        setting_number("x", -1e-300)


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ('{ name = "cob", virt_mass = 0.0 }', "virt_mass"),
        ('{ name = "cob", spring = -3.0 }', "spring"),
        ('{ name = "greedy", steer_rate_scale = 1.5 }', "steer_rate_scale"),
    ],
)
def test_a_bad_value_in_a_sweep_file_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], table: str, field: str
) -> None:
    from icmplan.cli import main

    sweep = tmp_path / "bad.toml"
    sweep.write_text(
        f"scenarios = [{json.dumps(str(STEP90))}]\ncontrollers = [{table}]\n",
        encoding="utf-8",
    )
    code = main(["sweep", str(sweep), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("icmplan: error: "), err
    assert f"'{field}'" in lines[0] and "bad.toml" in lines[0], err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
