"""AddSafetyFilter forwards every SafetyFilter option and connects the
optional inputs."""

import inspect

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.solvers import GurobiSolver
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

import ptsf_drake as ptsf
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.wiring import FORWARDED_OPTIONS

Q_START = [-1.0, 0.7, 1.0, 0.6]
SCHEDULE = ptsf.PrescribedTimeSchedule(T=3.0, c=4.0, mu2_max=6.25, blend=2.5)
# Not forwarded by name: AddSafetyFilter passes these itself.
# implicit_damping_step_s is forwarded too, with its own default (the
# simulated plant's time step; tests/test_discrete_damping.py).
OWN = {"self", "plant", "barriers", "schedule", "period_s", "implicit_damping_step_s"}


def _arm(nu_nom=(-1.0, -2.0, -3.0, -4.0), **options):
    """arm4 with a constant nominal torque, the tool guarded against a ball
    and a table; with ``connect=True``, constant disturbance and nominal
    acceleration (``nu_nom``) inputs; returns the filter and its context."""
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(builder, time_step=1e-3)
    parser = Parser(plant)
    ptsf.ConfigureParser(parser)
    parser.AddModels(url="package://ptsf_drake/arm4.urdf")
    plant.Finalize()
    plant.SetDefaultPositions(Q_START)
    tau = builder.AddSystem(ConstantVectorSource([1.0, 2.0, 3.0, 4.0]))
    dhat = builder.AddSystem(ConstantVectorSource([0.1, 0.2, 0.3, 0.4]))
    nu = builder.AddSystem(ConstantVectorSource(list(nu_nom)))
    tool = ptsf.ControlPoint(frame="tool")
    barriers = [
        ptsf.PointBarrier(
            barrier=ptsf.SphereBarrier(center_m=[0.69, 0.0, 0.46], radius_m=0.12),
            point=tool,
        ),
        ptsf.PointBarrier(
            barrier=ptsf.PlaneBarrier(normal=[0, 0, 1], offset_m=0.05), point=tool
        ),
    ]
    connect = options.pop("connect", False)
    dut = ptsf.AddSafetyFilter(
        builder=builder,
        plant=plant,
        nominal_torque=tau.get_output_port(),
        barriers=barriers,
        schedule=SCHEDULE,
        disturbance_torque=dhat.get_output_port() if connect else None,
        nominal_acceleration=nu.get_output_port() if connect else None,
        **options,
    )
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return dut, dut.GetMyContextFromRoot(context)


def test_every_filter_keyword_is_forwarded_with_its_default():
    """A new SafetyFilter keyword must be added to AddSafetyFilter (same name,
    same default) and to FORWARDED_OPTIONS."""
    own = inspect.signature(ptsf.SafetyFilter.__init__).parameters
    wired = inspect.signature(ptsf.AddSafetyFilter).parameters
    assert set(own) - OWN == set(FORWARDED_OPTIONS)
    for key in FORWARDED_OPTIONS:
        assert wired[key].kind is inspect.Parameter.KEYWORD_ONLY
        assert wired[key].default == own[key].default, key
    assert wired["period_s"].default == own["period_s"].default


def test_options_reach_the_filter():
    limits = ([-5.0, -6.0, -7.0, -8.0], [5.0, 6.0, 7.0, 8.0])
    dut, context = _arm(margin_rad_s2=0.25, torque_limits=limits, record_timing=True)
    assert dut.margin_rad_s2 == 0.25
    np.testing.assert_array_equal(dut.torque_limits[0], limits[0])
    np.testing.assert_array_equal(dut.torque_limits[1], limits[1])
    # record_timing: the timings are readable (they raise otherwise).
    assert dut.tick_durations_s(context).shape == (0,)
    default, context = _arm()
    assert default.margin_rad_s2 == 0.0 and default.torque_limits is None
    with pytest.raises(ConfigurationError, match="record_timing=True"):
        default.tick_durations_s(context)


def test_active_tolerance_reaches_the_filter():
    """At rest, h > 0, nu_nom = 0: each row's slack is k0 h > 0 (eq. 23), so no
    row is active at the default tolerance; with a tolerance far above every
    slack, both are."""
    for tolerance, expected in ((1e-6, [0.0, 0.0]), (1e9, [1.0, 1.0])):
        dut, context = _arm(nu_nom=[0.0] * 4, connect=True, active_tolerance=tolerance)
        dut.ExecuteInitializationEvents(context)
        events = dut.AllocateDiscreteVariables()
        dut.CalcForcedDiscreteVariableUpdate(context, events)
        diag = events.get_vector(1).CopyToVector()
        active = diag[dut.diagnostics_slices()["active"]]
        np.testing.assert_array_equal(active, expected)


def test_solver_reaches_the_filter():
    with pytest.raises(ConfigurationError, match="Gurobi is not available"):
        _arm(solver=GurobiSolver())


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"margin_rad_s2": -1.0}, r"margin_rad_s2=-1.0 must be a finite number >= 0"),
        ({"torque_limits": ([1.0], [2.0])}, r"torque_limits=.*each 4 numbers"),
        ({"torque_limits": ([1.0] * 4, [0.0] * 4)}, r"below its upper limit"),
    ],
)
def test_bad_option_gives_the_filters_error(options, message):
    with pytest.raises(ConfigurationError, match=message):
        _arm(**options)


def test_unknown_option_is_refused():
    with pytest.raises(TypeError, match="margin_rad"):
        _arm(margin_rad=0.1)


def test_optional_inputs_are_connected():
    dut, context = _arm(connect=True)
    np.testing.assert_array_equal(
        dut.get_disturbance_torque_input_port().Eval(context), [0.1, 0.2, 0.3, 0.4]
    )
    np.testing.assert_array_equal(
        dut.get_nominal_acceleration_input_port().Eval(context), [-1, -2, -3, -4]
    )
    dut, context = _arm()
    assert not dut.get_disturbance_torque_input_port().HasValue(context)
    assert not dut.get_nominal_acceleration_input_port().HasValue(context)
