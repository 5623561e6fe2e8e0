"""momobs-jax: momentum observers for robot external-torque estimation, in JAX.

The first-order momentum observer and the sliding-mode observers SOSM and SOSML of
"Sliding Mode Momentum Observers for Estimation of External Torques and Joint
Acceleration", as pure ``jit``/``vmap``/``grad``-able scan functions on MuJoCo MJX dynamics.

Nothing global happens at import: float64 stays opt-in (``jax.config.update(
"jax_enable_x64", True)`` in your own code) and no XLA flags are set.
"""

from momobs_jax import logs, metrics
from momobs_jax._version import __version__ as __version__
from momobs_jax.contact.candidates import Candidates, contact_candidates
from momobs_jax.contact.localize import Localization, localize
from momobs_jax.gains_file import GainsFileError, load_gains
from momobs_jax.logs.payload import with_payload
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.gains import (
    PAPER_GAINS,
    DOBGains,
    ESOGains,
    FilteredFOGains,
    FirstOrderGains,
    Gains,
    KalmanGains,
    SecondOrderGains,
    SOSMGains,
    SOSMLGains,
    SteadyKalmanGains,
    critically_damped,
)
from momobs_jax.observers.inputs import ObserverInput, check_inputs
from momobs_jax.observers.kalman import steady_kalman_gains
from momobs_jax.observers.poles import PoleRegion, discrete_poles
from momobs_jax.observers.registry import (
    check_gains,
    default_gains,
    observers,
    register_observer,
)
from momobs_jax.observers.rollout import (
    FIRST_ORDER,
    SLIDING_MODE,
    SLIDING_MODE_IMPLICIT,
    Observer,
    observe,
    rollout,
)
from momobs_jax.observers.stability import (
    DiscreteStability,
    DiscretizationWarning,
    discrete_stability,
)
from momobs_jax.observers.stats import Stats, observe_stats, stats_metrics
from momobs_jax.robots.bundled import point_mass
from momobs_jax.robots.edit import (
    with_contact_geometry,
    with_friction_loss,
    with_options,
    with_torque_control,
)
from momobs_jax.robots.load import load_robot
from momobs_jax.robots.perturb import perturb_inertia
from momobs_jax.robots.robot import Robot, RobotTerms
from momobs_jax.robots.scene import with_obstacle
from momobs_jax.sim import profiles
from momobs_jax.sim.estimation import RobotEstimate, acceleration, estimate, wrench
from momobs_jax.sim.simulate import (
    PAPER_NOISE,
    Controller,
    Disturbance,
    Friction,
    GroundTruth,
    Noise,
    Reference,
    Trajectory,
    default_controller,
    hold_reference,
    loop_radius,
    no_disturbance,
    simulate,
    sinusoid_reference,
    smooth_move_reference,
)
from momobs_jax.studies.config import StudyConfig
from momobs_jax.studies.metrics import MetricKey
from momobs_jax.studies.runner import (
    StudyConfigError,
    StudyResult,
    StudyWarning,
    check_study_config,
    load_study,
    load_study_config,
    run_study,
)
from momobs_jax.studies.step_response import StepResponse, step_response
from momobs_jax.theory.certify import Certificate, certify, verify_certificate
from momobs_jax.theory.design import (
    delta_from_lipschitz,
    linear_gains_for_cutoff,
    min_feasible_gains,
    paper_heuristic,
)
from momobs_jax.theory.theorem1 import (
    Delta,
    Theorem1Margins,
    bound_S1,
    bound_S2,
    bound_T1,
    bound_T2,
    theorem1,
)

__all__ = [
    "Certificate",
    "certify",
    "verify_certificate",
    "Stats",
    "default_gains",
    "observers",
    "register_observer",
    "observe_stats",
    "stats_metrics",
    "Delta",
    "Theorem1Margins",
    "bound_S1",
    "bound_S2",
    "bound_T1",
    "bound_T2",
    "delta_from_lipschitz",
    "linear_gains_for_cutoff",
    "min_feasible_gains",
    "paper_heuristic",
    "theorem1",
    "FIRST_ORDER",
    "PAPER_NOISE",
    "Controller",
    "Disturbance",
    "Friction",
    "Noise",
    "Reference",
    "RobotEstimate",
    "RobotTerms",
    "StepResponse",
    "StudyConfigError",
    "StudyResult",
    "Trajectory",
    "acceleration",
    "default_controller",
    "estimate",
    "hold_reference",
    "no_disturbance",
    "logs",
    "metrics",
    "profiles",
    "simulate",
    "sinusoid_reference",
    "smooth_move_reference",
    "step_response",
    "with_obstacle",
    "with_payload",
    "with_contact_geometry",
    "with_friction_loss",
    "with_options",
    "with_torque_control",
    "GroundTruth",
    "loop_radius",
    "wrench",
    "PAPER_GAINS",
    "SLIDING_MODE",
    "SLIDING_MODE_IMPLICIT",
    "DiscreteStability",
    "DiscretizationWarning",
    "discrete_stability",
    "discrete_poles",
    "PoleRegion",
    "localize",
    "Localization",
    "contact_candidates",
    "Candidates",
    "StudyWarning",
    "GainsFileError",
    "MetricKey",
    "StudyConfig",
    "load_gains",
    "Estimate",
    "DOBGains",
    "ESOGains",
    "FilteredFOGains",
    "FirstOrderGains",
    "KalmanGains",
    "SecondOrderGains",
    "SteadyKalmanGains",
    "steady_kalman_gains",
    "Gains",
    "Observer",
    "ObserverInput",
    "Robot",
    "SOSMGains",
    "SOSMLGains",
    "check_gains",
    "check_inputs",
    "check_study_config",
    "critically_damped",
    "load_robot",
    "load_study",
    "load_study_config",
    "observe",
    "perturb_inertia",
    "point_mass",
    "rollout",
    "run_study",
]
