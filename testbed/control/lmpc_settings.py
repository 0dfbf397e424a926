"""The settings of the Koopman MPC (``testbed.control.lmpc.KoopmanLMPC``) and of its QP solver, checked."""

from __future__ import annotations

import dataclasses
from typing import Any

from testbed.car.vehicle import STEER_MAX_RAD, THROTTLE_MAX
from testbed.control.hessian import HESSIANS
from testbed.control.lifted import N_INPUTS, N_REFERENCE
from testbed.control.plan import TRACKING_WEIGHTS, check_solver_fields, is_real
from testbed.control.qp_backends import SOLVERS
from testbed.errors import ConfigError

FRAMES = ("world", "reference", "car")
"""The coordinate frames an LMPC can plan in (``LMPCSettings.frame``)."""
WARM_STARTS = ("plan", "unconstrained")
"""Where an LMPC's warm start puts the inputs (``LMPCSettings.warm_start_from``)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class LMPCSettings:
    """Settings of ``KoopmanLMPC`` (paper eq. 19) and of its OSQP solver.

    The default weights are ``testbed.control.TRACKING_WEIGHTS`` (Bryson's rule; the NMPC uses the same);
    the rate weights only damp chatter.

    Attributes:
        horizon: prediction and control horizon H, steps.
        q: weights Q on the errors of (x, y, theta, v), ``[1/m^2, 1/m^2, 1/rad^2, s^2/m^2]``, each >= 0.
        p: weights P on the input rates ((u_k - u_k-1) / dt) of (tau, delta_cmd), ``[s^2, s^2/rad^2]``, >= 0.
        u_min: lower input bounds (tau, delta_cmd), ``[-, rad]``; default the actuator range.
        u_max: upper input bounds, ``[-, rad]``, each > the lower one.
        eps_abs: OSQP absolute tolerance.
        eps_rel: OSQP relative tolerance.
        max_iter: OSQP iteration limit per solve.
        check_termination: OSQP checks convergence every this many iterations (0: only at ``max_iter``).
        adaptive_rho_interval: OSQP adapts its step size rho every this many iterations (0 lets OSQP pick
            the interval from its setup time, which makes iteration counts vary from run to run).
        alpha: OSQP's ADMM relaxation parameter, in (0, 2) (OSQP's own default is 1.6; why 1.4:
            ``docs/notes.md``).
        polish: OSQP solution polishing.
        verbose: OSQP printing.
        warm_start: warm-start each solve (else OSQP starts cold): the duals from the shifted previous ones, the
            inputs as ``warm_start_from`` says.
        warm_start_from: ``"plan"`` (the shifted previous plan) or ``"unconstrained"`` (the QP's minimizer
            without its bounds, clipped to them, from the held Hessian's inverse: with ``hessian="exact"``, an
            inversion every step). OSQP only: DAQP starts from its previous working set.
        delay_s: the loop's known delay between a measurement and the moment a command computed from it
            reaches the actuators, s (``testbed.realism``: the actuation latency, plus the sensing latency when
            no estimator runs), compensated to the nearest model step.
        compensate_delay: predict the measured state forward over ``delay_s`` with the model and the commands
            already sent but not yet applied, and plan from there (``delay_s`` > 0 only).
        frame: the coordinates the model plans in: ``"world"`` (as measured), ``"reference"`` (moved and turned
            so that the reference's next pose is the origin, heading 0: errors in the path's frame) or ``"car"``
            (so that the measured pose is: the heading re-anchored at 0 every step). The car's motion is the
            same in any frame; a model that is not (a constant input matrix B steers one way at every heading)
            plans as it would at the anchor's heading.
        hessian: the LTV-MPC's QP Hessian (``testbed.control.hessian``): ``"exact"`` (this step's, refactored
            every step) or ``"keep"`` (the held one while this step's Gamma differs from its by at most
            ``hessian_tolerance``); the gradient is exact at the plan in both. A linear model's is constant.
        hessian_tolerance: with ``hessian="keep"``, the largest change of an entry of Gamma (d outputs / d
            inputs) that keeps the held Hessian, as a fraction of the largest entry of the Gamma it was made of.
        solver: the QP solver (``testbed.control.qp_backends``): ``"osqp"`` (the OSQP fields above apply) or
            ``"daqp"`` (a dense active-set solver, to its own tolerances; of the fields above it takes ``max_iter``
            as its iteration limit).
    """

    horizon: int = 20
    q: tuple[float, ...] = TRACKING_WEIGHTS
    p: tuple[float, ...] = (1e-3, 1e-3)
    u_min: tuple[float, ...] = (-THROTTLE_MAX, -STEER_MAX_RAD)
    u_max: tuple[float, ...] = (THROTTLE_MAX, STEER_MAX_RAD)
    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 4000
    check_termination: int = 5
    adaptive_rho_interval: int = 25
    alpha: float = 1.4
    polish: bool = False
    verbose: bool = False
    warm_start: bool = True
    warm_start_from: str = "plan"
    delay_s: float = 0.0
    compensate_delay: bool = True
    frame: str = "world"
    hessian: str = "exact"
    hessian_tolerance: float = 0.005
    solver: str = "osqp"

    def __post_init__(self) -> None:
        choices_of = (("frame", FRAMES), ("warm_start_from", WARM_STARTS), ("hessian", HESSIANS), ("solver", SOLVERS))
        for name, choices in choices_of:
            if (value := getattr(self, name)) not in choices:
                raise ConfigError(f"LMPCSettings: {name} must be one of {', '.join(choices)}, got {value!r}")
        for name in ("delay_s", "hessian_tolerance"):
            if not (is_real(value := getattr(self, name)) and value >= 0):
                raise ConfigError(f"LMPCSettings: {name} must be a finite number >= 0, got {value!r}")
        if not isinstance(self.compensate_delay, bool):
            raise ConfigError(f"LMPCSettings: compensate_delay must be a bool, got {self.compensate_delay!r}")
        for name, low in (("horizon", 1), ("max_iter", 1), ("check_termination", 0), ("adaptive_rho_interval", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"LMPCSettings: {name} must be an integer >= {low}, got {value!r}")
        for name, size in (("q", N_REFERENCE), ("p", N_INPUTS), ("u_min", N_INPUTS), ("u_max", N_INPUTS)):
            value = getattr(self, name)
            if not (isinstance(value, tuple) and len(value) == size and all(is_real(v) for v in value)):
                raise ConfigError(f"LMPCSettings: {name} must be a tuple of {size} finite numbers, got {value!r}")
            if name in ("q", "p") and min(value) < 0:
                raise ConfigError(f"LMPCSettings: {name} weights must be >= 0, got {value!r}")
        if not all(lo < hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            raise ConfigError(f"LMPCSettings: u_min must be below u_max, got u_min={self.u_min}, u_max={self.u_max}")
        check_solver_fields(
            "LMPCSettings", self, tolerances=("eps_abs", "eps_rel"), flags=("polish", "verbose", "warm_start")
        )
        if not (is_real(self.alpha) and 0.0 < self.alpha < 2.0):
            raise ConfigError(f"LMPCSettings: alpha must be a number in (0, 2), got {self.alpha!r}")

    def osqp_settings(self) -> dict[str, Any]:
        """The keyword settings passed to ``osqp.OSQP.setup``."""
        return {
            "eps_abs": float(self.eps_abs),
            "eps_rel": float(self.eps_rel),
            "max_iter": self.max_iter,
            "check_termination": self.check_termination,
            "adaptive_rho_interval": self.adaptive_rho_interval,
            "polishing": self.polish,
            "verbose": self.verbose,
            "warm_starting": self.warm_start,
            "alpha": float(self.alpha),
        }
