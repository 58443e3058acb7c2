"""The study's real-arm options: scenario fields, YAML, the command line, the
diagram they build, and the torque fuzziness measure.

The paper's defaults build the paper's diagram (no observer, no friction, no
margin, no torque limits); ``robust`` adds exactly the pieces it says; every
option is also a YAML field, refused with a message naming it when out of
range; ``friction_velocity_scale_rad_s`` is raised to each joint's
discrete-plant floor.
"""

import numpy as np
import pytest

from ptsf_drake.baxter.diagram import MakeStudyDiagram
from ptsf_drake.baxter.metrics import torque_fuzziness
from ptsf_drake.baxter.model import EFFORT_LIMITS_NM, MakeBaxterPlant
from ptsf_drake.baxter.robustness import (
    EXPERIMENT_FRICTION_NM,
    EXPERIMENT_NOISE_RAD_S,
    conservatism_claim,
    fuzziness_claim,
)
from ptsf_drake.baxter.scenario import (
    OBSERVER_GAINS_PER_S,
    ROBUST_MARGIN_RAD_S2,
    Scenario,
    load_scenario,
)
from ptsf_drake.baxter.simulation import SimulationLog
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.friction import velocity_scale_floor
from ptsf_drake.run import _parser, main, scenario_from_args


def test_the_paper_defaults_build_the_paper_diagram():
    sc = Scenario()
    assert not sc.robust and not sc.torque_limits and sc.friction_nm == [0.0] * 7
    study = MakeStudyDiagram(sc)
    assert study.observer is None and study.friction is None
    assert study.safety_filter.margin_rad_s2 == 0.0
    assert study.safety_filter.torque_limits is None
    assert not study.nominal.get_disturbance_torque_input_port().HasValue(
        study.nominal.GetMyContextFromRoot(study.diagram.CreateDefaultContext())
    )


def test_robust_adds_the_observer_the_margin_and_the_limits():
    study = MakeStudyDiagram(Scenario(robust=True))
    observer = study.observer
    assert observer is not None
    np.testing.assert_array_equal(observer.gain_per_s, OBSERVER_GAINS_PER_S)
    assert observer.period_s == Scenario().control_period_s
    assert study.safety_filter.margin_rad_s2 == ROBUST_MARGIN_RAD_S2
    np.testing.assert_array_equal(
        study.safety_filter.torque_limits[1], EFFORT_LIMITS_NM
    )
    # The estimate reaches the controller and the filter; the filter's torque
    # reaches the observer.
    context = study.diagram.CreateDefaultContext()
    observer_context = observer.GetMyMutableContextFromRoot(context)
    observer.GetOutputPort("disturbance_torque")  # the port exists
    dhat = np.arange(7.0)
    observer_context.SetDiscreteState(0, dhat)
    for system in (study.nominal, study.safety_filter):
        port = system.get_disturbance_torque_input_port()
        np.testing.assert_array_equal(
            port.Eval(system.GetMyContextFromRoot(context)), dhat
        )
    assert "disturbance_torque" in study.loggers


def test_friction_velocity_scale_is_floored_per_joint():
    sc = Scenario(friction_nm=[0.5] * 7, friction_velocity_scale_rad_s=0.01)
    study = MakeStudyDiagram(sc)
    floor = velocity_scale_floor(
        plant=MakeBaxterPlant(), friction_nm=0.5, time_step_s=1e-3, q=sc.q_start
    )
    v_s = study.friction.velocity_scale_rad_s
    np.testing.assert_allclose(v_s, np.maximum(0.01, floor))
    assert v_s[:4].tolist() == [0.01] * 4  # the heavy joints: the field itself
    assert 0.8 < v_s[6] < 1.0  # w2: the floor (0.9 rad/s at 0.5 N m)
    np.testing.assert_array_equal(study.friction.friction_nm, [0.5] * 7)


def test_every_option_is_a_yaml_field(tmp_path):
    path = tmp_path / "real_arm.yaml"
    path.write_text(
        "robust: true\n"
        "observer_gains_per_s: [10, 10, 10, 10, 100, 100, 1000]\n"
        "robust_margin_rad_s2: 0.01\n"
        "torque_limits: true\n"
        "friction_nm: [1.0, 1.0, 0.5, 0.5, 0.2, 0.2, 0.1]\n"
        "friction_velocity_scale_rad_s: 0.02\n"
    )
    sc = load_scenario(path)
    assert sc.robust and sc.torque_limits
    assert sc.observer_gains_per_s == [10, 10, 10, 10, 100, 100, 1000]
    assert sc.robust_margin_rad_s2 == 0.01
    assert sc.friction_nm == [1.0, 1.0, 0.5, 0.5, 0.2, 0.2, 0.1]
    assert sc.friction_velocity_scale_rad_s == 0.02


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"robust": 1}, "robust=1 must be true or false"),
        ({"torque_limits": "yes"}, "torque_limits='yes' must be true or false"),
        ({"friction_nm": [0.5] * 6}, "friction_nm=.* must be 7 finite numbers"),
        ({"friction_nm": [-0.1] + [0.0] * 6}, r"friction_nm\[0\]=-0.1 must be >= 0"),
        ({"friction_velocity_scale_rad_s": 0.0}, "friction_velocity_scale_rad_s=0.0"),
        ({"observer_gains_per_s": [0.0] * 7}, r"observer_gains_per_s\[0\]=0.0"),
        (
            {"observer_gains_per_s": [1500.0] * 7},
            r"must be in \(0, 1/control_period_s\] = \(0, 1000\]",
        ),
        ({"robust_margin_rad_s2": -1.0}, "robust_margin_rad_s2=-1.0 must be >= 0"),
    ],
)
def test_bad_real_arm_options_are_refused_naming_the_field(changes, message):
    with pytest.raises(ConfigurationError, match=message):
        Scenario(**changes).validate()


def test_cli_flags_set_the_fields():
    def scenario(*argv):
        return scenario_from_args(_parser().parse_args(list(argv)))

    assert scenario("--friction-nm", "0.7").friction_nm == [0.7] * 7
    assert scenario("--robust").robust
    assert scenario("--torque-limits").torque_limits
    paper = scenario()
    assert not paper.robust and not paper.torque_limits
    experiment = scenario("--experiment")
    assert experiment.friction_nm == [EXPERIMENT_FRICTION_NM] * 7
    assert experiment.velocity_noise_std_rad_s == EXPERIMENT_NOISE_RAD_S
    assert not experiment.robust
    mine = scenario("--experiment", "--velocity-noise", "0.01", "--friction-nm", "1")
    assert mine.velocity_noise_std_rad_s == 0.01 and mine.friction_nm == [1.0] * 7


def test_cli_refuses_negative_friction(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--friction-nm", "-1", "--quiet"])
    assert exit_info.value.code == 2
    assert "friction_nm[0]=-1.0 must be >= 0" in capsys.readouterr().err


def test_help_says_what_robust_turns_on(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in (
        "--robust turns on",
        "disturbance observer",
        "robust_margin_rad_s2",
        "torque limits",
        "--experiment",
    ):
        assert words in text, words


# ---- the torque fuzziness -----------------------------------------------------


def _log_with_torque(tau: np.ndarray) -> SimulationLog:
    n = tau.shape[0]
    zeros = np.zeros((n, 7))
    return SimulationLog(
        t=np.arange(n) * 1e-3,
        q=zeros,
        v=zeros,
        q_desired=zeros,
        v_desired=zeros,
        vdot_desired=zeros,
        tau_nominal=tau,
        tau_safe=tau,
        h=np.zeros((n, 0)),
        hdot=np.zeros((n, 0)),
        active=np.zeros((n, 0), dtype=bool),
        qp_status=np.zeros(n, dtype=int),
        delta_tau_norm=np.zeros(n),
        sigma_min_J=np.zeros(n),
        p_tool=np.zeros((n, 3)),
        p_tool_desired=np.zeros((n, 3)),
        barrier_names=[],
        qp_failures=0,
        wall_time_s=0.0,
        tick_durations_s=np.zeros(0),
        scenario=Scenario(),
    )


def test_fuzziness_is_the_std_of_white_noise_on_a_smooth_torque(rng):
    """A smooth torque (gravity-like, tens of N m over the 6 s) with steps
    where a filter switches on, plus white noise of std sigma_j: the measure
    recovers sigma_j to a few percent (a median of 6000 samples), and is ~0
    without the noise."""
    t = np.arange(6001) * 1e-3
    smooth = 40 * np.sin(0.5 * t)[:, None] * np.linspace(1, 0.1, 7)
    smooth[3000:] += 5.0  # a step
    sigma = np.array([0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005])
    noisy = smooth + rng.normal(size=smooth.shape) * sigma
    ratio = torque_fuzziness(_log_with_torque(noisy)) / sigma
    np.testing.assert_allclose(ratio, 1.0, rtol=0.1)
    assert np.mean(ratio) == pytest.approx(1.0, rel=0.03)
    assert np.all(torque_fuzziness(_log_with_torque(smooth)) < 0.01 * sigma.min())


def test_the_claims_are_judged_as_stated():
    sim = {"final_table_gap_m": 0.009, "final_tool_error_m": 0.012}
    more = {"final_table_gap_m": 0.02, "final_tool_error_m": 0.03}
    assert conservatism_claim(sim, more)["holds"]
    assert not conservatism_claim(more, sim)["holds"]
    equal = {
        "a": {"torque_fuzziness_nm": [1.0, 2.0]},
        "b": {"torque_fuzziness_nm": [1.4, 1.5]},
    }
    verdict = fuzziness_claim(equal)
    assert verdict["holds"] and verdict["ratio_per_joint"] == pytest.approx(
        [1.4, 2 / 1.5]
    )
    apart = {"a": {"torque_fuzziness_nm": [1.0]}, "b": {"torque_fuzziness_nm": [2.0]}}
    assert not fuzziness_claim(apart)["holds"]
