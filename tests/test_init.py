"""The top-level API: every exported name resolves, and ``import icmplan`` stays light."""

from __future__ import annotations

import subprocess
import sys

import pytest

import icmplan


@pytest.mark.parametrize("name", icmplan.__all__)
def test_every_exported_name_resolves(name: str) -> None:
    assert getattr(icmplan, name) is not None
    assert name in dir(icmplan)


def test_lazy_names_are_the_defining_modules_objects() -> None:
    from icmplan.controllers import make_controller
    from icmplan.planner import plan
    from icmplan.runfile import Run, load_run, summarize
    from icmplan.scenario import Scenario, load_scenario
    from icmplan.sim import simulate

    assert icmplan.simulate is simulate and icmplan.plan is plan
    assert (icmplan.Run, icmplan.load_run, icmplan.summarize) == (Run, load_run, summarize)
    assert (icmplan.Scenario, icmplan.load_scenario) == (Scenario, load_scenario)
    assert icmplan.make_controller is make_controller


def test_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = icmplan.nope  # type: ignore[attr-defined]


def test_import_icmplan_does_not_import_the_heavy_modules() -> None:
    code = (
        "import sys, icmplan; "
        "print(sorted(m for m in ('icmplan.planner', 'icmplan.sim', 'icmplan.ocp', "
        "'icmplan.smoothing', 'icmplan.controllers', 'matplotlib', 'ruckig') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
