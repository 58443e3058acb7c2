"""``python -m ptsf_drake.tools.bus_study``: a case runs, a bad one is refused."""

import pytest

from ptsf_drake.bus.config import LoadGuardConfig
from ptsf_drake.tools import bus_study


@pytest.mark.slow  # a lockstep bus case (3-4 s)
def test_a_delayed_case_with_the_mass_shaped_commander_stays_safe():
    config = LoadGuardConfig(str(bus_study._ROOT / "models" / "panda_guard.yaml"))
    cases = bus_study._cases(config.safety_filter.period_s)
    _, h, core = bus_study.RunCase(config, 0.8, **cases["command 5 periods late"])
    assert h.min() >= -1e-4
    assert core.counters.holds == 0  # the delay is no fault the guard holds for
    _, h, _ = bus_study.RunCase(config, 0.8, **cases["no guard"])
    assert h.min() < -1e-4  # the sweep goes into the box without the guard


@pytest.mark.slow  # a lockstep bus case (4 s)
def test_the_velocity_mode_case_servoes_the_arm_behind_the_guard(capsys):
    config = LoadGuardConfig(str(bus_study._ROOT / "models" / "panda_guard.yaml"))
    config.mode = "velocity"
    cases = bus_study._cases(config.safety_filter.period_s)
    result, h, core = bus_study.RunCase(config, 0.8, **cases["command 2 periods late"])
    assert result.arm.mode == "velocity" and core.mode == "velocity"
    assert core.counters.filtered == len(result.t) and h.min() >= -1e-4
    _, h, _ = bus_study.RunCase(config, 0.8, **cases["no guard"])
    assert h.min() < -1e-4


def test_an_unknown_case_is_named(capsys):
    with pytest.raises(SystemExit) as exit_info:
        bus_study.main(["--cases", "no such case"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "'no such case'" in err and "no fault" in err
