"""twin.hardware's station builder and the arm driver's pacing check (no I/O: the drivers open
their links only at initialization)."""

import dataclasses as dc
import math
import time
import warnings

import pytest

from twin.scenario import LoadScenario, ScenarioError


@pytest.mark.parametrize("field, value", [("max_force", math.nan), ("read_timeout", -1.0)])
def test_make_hardware_station_validates_the_scenario(field, value):
    """As MakeStation(hardware=True) does: a NaN hardware.max_force once built, and the force
    check `force > max_force` was then never true (no force limit at all)."""
    from twin.hardware import MakeHardwareStation

    s = LoadScenario()
    setattr(s.hardware, field, value)
    with pytest.raises(ScenarioError, match=f"hardware.{field}"):
        MakeHardwareStation(s)


def _driver_at(sim_t: float):
    from twin.hardware import ArmCycleDriver

    driver = ArmCycleDriver(LoadScenario())
    context = driver.CreateDefaultContext()
    context.SetTime(sim_t)
    return driver, context


def test_an_unpaced_hardware_diagram_warns_once():
    """10 sim s in 0.5 s of wall clock since connecting, mid-descent: the sim clock runs ahead
    (a diagram left at Drake's rate 0), and every limit in sim seconds passes mid-cycle."""
    from twin.hardware import DESCEND, ArmState, PacingWarning

    driver, context = _driver_at(10.0)
    s = ArmState(step=DESCEND, t_connected=0.0, wall_connected=time.monotonic() - 0.5)
    with pytest.warns(PacingWarning, match=r"faster than real time \(10\.0 sim s in 0\.5 s.*"
                                           r"set_target_realtime_rate"):
        warned = driver._check_pace(context, s)
    assert warned == dc.replace(s, pace_warned=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert driver._check_pace(context, warned) is warned  # once


@pytest.mark.parametrize("sim_t, wall_ago, step", [
    (1.2, 1.0, "DESCEND"),  # paced (rate 1: never ahead; a little catch-up after connecting)
    (2.5, 1.0, "DESCEND"),  # within the slack of 2x + 1 s
    (10.0, 0.5, "IDLE"),  # idle: nothing of the rig's is timed
    (10.0, None, "DESCEND"),  # never connected (a state made by hand)
])
def test_a_paced_or_idle_hardware_diagram_does_not_warn(sim_t, wall_ago, step):
    from twin import hardware

    driver, context = _driver_at(sim_t)
    wall = 0.0 if wall_ago is None else time.monotonic() - wall_ago
    s = hardware.ArmState(step=getattr(hardware, step), wall_connected=wall)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert driver._check_pace(context, s) is s
