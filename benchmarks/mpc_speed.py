"""Per-step time of the Koopman MPC (testbed.mpc) against the same QP posed in CVXPY and solved by SCS.

A closed loop of ``--steps`` steps (default 600 = 20 s at 30 Hz) on the kinematic-bicycle plant tracks a
figure eight the same plant drove (``eight`` maneuver). The model is ``--model FILE`` (a ``testbed fit``
output; ``inputs="bilinear"`` files run the LTV-MPC), else a synthetic lifted model: ``lie-tower``
(N = 17, m = 2) fitted by EDMDc on six kinematic-bicycle runs (``--inputs`` picks linear or bilinear).

It prints, over the steps (median and p99, ms):
  - the LMPC step (``Plan.solve_time_s``: lift + QP data + OSQP update + solve), from an uninstrumented run;
  - its parts, from a second, instrumented run (wrappers add ~1 us each): the lift, the QP data (gradient,
    and for a bilinear model the linearization and Hessian), the OSQP update and warm start, the solve;
  - the same QPs (recorded from a first run) posed once in CVXPY with Parameters (1/2 |L U|^2 + g'U,
    box bounds; L the Hessian's Cholesky factor, a Parameter when the Hessian changes) and solved by SCS
    with the same tolerances and warm starts: per solve, parameter updates included (the lift and the
    gradient are handed to it, so the comparison favours CVXPY); and once the time of building the
    problem plus its first solve. The differences between their inputs say they solved the same problem
    (to tolerance: at 1e-5 the weakly penalized late-horizon inputs stay loose, so the plan's largest gap
    exceeds the applied input's).
The LMPC loop and the CVXPY+SCS solves alternate over ``--rounds`` rounds, so that a busy spell of this
shared machine slows both; the ratio CVXPY+SCS / LMPC is of the medians over all rounds, and each
round's ratio is printed too.
Targets (issue): LMPC median <= 0.5 ms, and >= 20x faster than CVXPY+SCS.

    python benchmarks/mpc_speed.py [--model runs/koopman/lie-tower.npz] [--inputs linear] [--steps 600]
        [--rounds 5] [--json]
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.linalg

from testbed import KinematicBicyclePlant, make_maneuver, simulate
from testbed.control import lmpc as mpc
from testbed.control.lmpc import SOLVED, KoopmanLMPC, LMPCSettings
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.snapshots import lift_state

TRAINING = (
    ("skidpad", {"delta": 0.2, "tau": 0.4}),
    ("skidpad", {"delta": 0.45, "tau": 0.8, "direction": "cw"}),
    ("slalom", {"tau": 0.6}),
    ("slalom", {"tau": 0.3, "delta": 0.5}),
    ("eight", {"tau": 0.4}),
    ("straight", {"tau": 0.9}),
)


def synthetic_model(inputs: str) -> KoopmanEDMDc:
    """``lie-tower`` (N = 17) fitted on six 10 s kinematic-bicycle runs."""
    plant = KinematicBicyclePlant()
    runs = [simulate(plant, make_maneuver(n, p), duration_s=10, run_id=f"r{i}") for i, (n, p) in enumerate(TRAINING)]
    return KoopmanEDMDc(make_dictionary("lie-tower"), ridge=1e-8, inputs=inputs).fit(runs)


def closed_loop(controller: KoopmanLMPC, target: np.ndarray, each: Callable | None = None) -> dict[str, np.ndarray]:
    """The loop from rest at the target's first pose; ``each(controller, x, window)`` runs before each step."""
    plant = KinematicBicyclePlant()
    x = lift_state(plant.reset(x=target[0, 0], y=target[0, 1], theta=target[0, 2]).as_array())
    controller.reset(x, np.zeros(2))
    out = defaultdict(list)
    for k in range(len(target) - 1):
        window = target[np.minimum(np.arange(k + 1, k + 1 + controller.horizon), len(target) - 1), :4]
        if each is not None:
            each(controller, x, window)
        plan = controller.step(x, window)
        out["total"].append(plan.solve_time_s)
        out["iterations"].append(plan.iterations)
        out["solved"].append(plan.status == SOLVED)
        out["inputs"].append(plan.inputs.ravel())
        x = lift_state(plant.step(*plan.u).as_array())
        out["error"].append(float(np.hypot(*(x[:2] - target[k + 1, :2]))))
    return {key: np.array(value) for key, value in out.items()}


def instrumented_parts(model: Any, settings: LMPCSettings, target: np.ndarray) -> dict[str, np.ndarray]:
    """Per-step time of the lift, the OSQP update + warm start, the solve and the rest (the QP data)."""
    controller = KoopmanLMPC(copy.deepcopy(model), settings)
    calls: dict[str, list[float]] = defaultdict(list)

    def timed(obj: Any, method: str) -> None:
        original = getattr(obj, method)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            result = original(*args, **kwargs)
            calls[method].append(time.perf_counter() - start)
            return result

        setattr(obj, method, wrapper)  # on the instance (or module): each step calls each once

    timed(controller, "_lift")  # the controller's lift of the measured state (the model's lift_one)
    for method in ("update", "warm_start"):
        timed(controller.solver, method)
    original_solve = mpc.osqp_solve
    timed(mpc, "osqp_solve")
    try:
        total = closed_loop(controller, target)["total"]
    finally:
        mpc.osqp_solve = original_solve
    parts = {"lift": np.array(calls["_lift"]), "update": np.add(calls["update"], calls["warm_start"])}
    parts["solve"] = np.array(calls["osqp_solve"])
    parts["qp data"] = total - parts["lift"] - parts["update"] - parts["solve"]
    return parts


def record_qps(model: Any, settings: LMPCSettings, target: np.ndarray) -> list[tuple[np.ndarray, ...]]:
    """(Hessian, gradient, lower, upper) of every step's QP, from a closed loop of the LMPC."""
    recorded: list[tuple[np.ndarray, ...]] = []

    def record(controller: KoopmanLMPC, x: np.ndarray, window: np.ndarray) -> None:
        qp = controller.qp(x, window)
        upper = qp.P.toarray()
        recorded.append((upper + np.triu(upper, 1).T, qp.q, qp.lower, qp.upper))

    closed_loop(KoopmanLMPC(model, settings), target, record)
    return recorded


class CvxpyScs:
    """The recorded QPs posed once in CVXPY with Parameters and solved by SCS (warm-started)."""

    def __init__(self, recorded: list[tuple[np.ndarray, ...]], settings: LMPCSettings) -> None:
        start = time.perf_counter()
        self.recorded, size = recorded, len(recorded[0][1])
        self.changing = not all(np.array_equal(r[0], recorded[0][0]) for r in recorded)
        self.u, self.g = cp.Variable(size), cp.Parameter(size)
        self.chol = cp.Parameter((size, size)) if self.changing else self.factor(recorded[0][0])
        bounds = [self.u >= recorded[0][2], self.u <= recorded[0][3]]
        self.problem = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(self.chol @ self.u) + self.g @ self.u), bounds)
        self.options = {"solver": cp.SCS, "warm_start": True, "eps_abs": settings.eps_abs, "eps_rel": settings.eps_rel}
        self.solve(0)
        self.construction_s = time.perf_counter() - start

    @staticmethod
    def factor(hessian: np.ndarray) -> np.ndarray:
        return scipy.linalg.cholesky(hessian)  # upper triangular R, R'R = P

    def solve(self, k: int) -> tuple[float, str, np.ndarray | None]:
        """Solve recorded QP ``k``: (seconds, parameter updates included; status; solution)."""
        hessian, gradient = self.recorded[k][:2]
        start = time.perf_counter()
        self.g.value = gradient
        if self.changing:
            self.chol.value = self.factor(hessian)
        self.problem.solve(**self.options)
        return time.perf_counter() - start, self.problem.status, self.u.value

    def run(self, osqp_inputs: np.ndarray) -> dict[str, Any]:
        """Every recorded QP in order: per-solve times, optimal count, |u_scs - u_osqp|."""
        times, optimal, gaps = [], 0, []
        for k in range(len(self.recorded)):
            elapsed, status, u = self.solve(k)
            times.append(elapsed)
            optimal += status == cp.OPTIMAL
            gaps.append(np.abs(u - osqp_inputs[k]) if u is not None else np.full(len(osqp_inputs[k]), np.inf))
        return {"per_solve": np.array(times), "optimal": optimal, "input_gap": np.array(gaps)}


def nmpc_and_tracking(model: Any, target: np.ndarray) -> dict[str, Any]:
    """The bicycle NMPC's per-step time on the same loop, and a 30 s LMPC tracking run of a MuJoCo eight on
    the MuJoCo plant, recorded to an .rrd, as a real-time factor (simulated s per wall s)."""
    import tempfile
    from pathlib import Path

    from testbed import MujocoPlant
    from testbed.control.closed_loop import run_closed_loop
    from testbed.control.nmpc import BicycleNMPC
    from testbed.outputs.recording import RunRecorder

    nmpc = closed_loop(BicycleNMPC(), target)
    reference = simulate(MujocoPlant(), make_maneuver("eight", {"tau": 0.8}), duration_s=30.0, seed=1)
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        with RunRecorder(Path(folder) / "track.rrd", run_id="bench", reference_xy=reference.states[:, :2]) as rec:
            run_closed_loop(MujocoPlant(), KoopmanLMPC(model), reference, recorder=rec)
        wall = time.perf_counter() - start
    return {"nmpc_step": stats(nmpc["total"]), "tracking_30s_realtime_factor": 30.0 / wall}


def stats(values: np.ndarray) -> dict[str, float]:
    return {"median_ms": float(np.median(values) * 1e3), "p99_ms": float(np.percentile(values, 99) * 1e3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a model file (.npz) to load; default: a synthetic lie-tower fit")
    parser.add_argument("--inputs", choices=("linear", "bilinear"), default="linear", help="synthetic model inputs")
    parser.add_argument("--steps", type=int, default=600, help="closed-loop steps")
    parser.add_argument("--horizon", type=int, default=20, help="MPC horizon H")
    parser.add_argument("--rounds", type=int, default=5, help="alternated LMPC / CVXPY+SCS measurement rounds")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    model = KoopmanEDMDc.load(args.model) if args.model else synthetic_model(args.inputs)
    settings = LMPCSettings(horizon=args.horizon)
    eight = make_maneuver("eight", {"tau": 0.6, "laps": 3.0})
    target = lift_state(simulate(KinematicBicyclePlant(), eight, duration_s=(args.steps + 1) / 30).states)
    KoopmanLMPC(model, settings).step(lift_state(np.zeros(6)), target[1 : 1 + args.horizon, :4])  # warm caches
    scs = CvxpyScs(record_qps(model, settings, target), settings)
    rounds, lmpc_steps, scs_solves = [], [], []
    for _ in range(args.rounds):  # alternated, so that a busy spell of the machine slows both
        plain = closed_loop(KoopmanLMPC(model, settings), target)
        scs_run = scs.run(plain["inputs"])
        lmpc_steps.append(plain["total"])
        scs_solves.append(scs_run["per_solve"])
        rounds.append(float(np.median(scs_run["per_solve"]) / np.median(plain["total"])))
    parts = instrumented_parts(model, settings, target)
    lmpc, per_solve = np.concatenate(lmpc_steps), np.concatenate(scs_solves)
    report = {
        "model": args.model or f"synthetic lie-tower ({args.inputs})",
        "N": int(model.A_.shape[0]),
        "inputs": model.inputs,
        "horizon": args.horizon,
        "steps": len(plain["total"]),
        "rounds": args.rounds,
        "lmpc_step": stats(lmpc),
        "lmpc_parts": {key: stats(value) for key, value in parts.items()},
        "osqp_iterations": {"median": float(np.median(plain["iterations"])), "max": int(plain["iterations"].max())},
        "lmpc_solved": int(plain["solved"].sum()),
        "tracking_rms_m": float(np.sqrt(np.mean(plain["error"] ** 2))),
        "cvxpy_scs_solve": stats(per_solve),
        "cvxpy_construction_and_first_solve_ms": scs.construction_s * 1e3,
        "cvxpy_optimal": scs_run["optimal"],
        "input_gap_osqp_vs_scs": {
            "u0_median": float(np.median(scs_run["input_gap"][:, :2].max(axis=1))),
            "u0_max": float(scs_run["input_gap"][:, :2].max()),
            "plan_max": float(scs_run["input_gap"].max()),
        },
        "speedup_median": float(np.median(per_solve) / np.median(lmpc)),
        "speedup_per_round": rounds,
        **nmpc_and_tracking(model, target),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    n = report["steps"]
    print(
        f"model {report['model']}: N = {report['N']}, inputs {report['inputs']}, H = {args.horizon}, {n} steps, "
        f"{args.rounds} rounds"
    )
    print(f"{'':34s}{'median ms':>11s}{'p99 ms':>10s}")
    rows = [("LMPC step (lift+update+solve)", report["lmpc_step"])]
    rows += [(f"  {key}", value) for key, value in report["lmpc_parts"].items()]
    rows += [("CVXPY+SCS solve (params set)", report["cvxpy_scs_solve"])]
    for label, value in rows:
        print(f"{label:34s}{value['median_ms']:11.3f}{value['p99_ms']:10.3f}")
    print(f"CVXPY construction + first solve: {report['cvxpy_construction_and_first_solve_ms']:.1f} ms")
    per_round = ", ".join(f"{r:.1f}" for r in report["speedup_per_round"])
    print(f"speedup (median CVXPY+SCS / median LMPC, all rounds): {report['speedup_median']:.1f}x (>= 20x)")
    print(f"  per round: {per_round}")
    iters = report["osqp_iterations"]
    print(f"OSQP iterations median {iters['median']:.0f}, max {iters['max']}; solved {report['lmpc_solved']}/{n}")
    gap = report["input_gap_osqp_vs_scs"]
    print(f"SCS optimal {report['cvxpy_optimal']}/{n}; |u_osqp - u_scs| (eps {settings.eps_abs:g} for both):")
    print(
        f"  applied input median {gap['u0_median']:.1e}, max {gap['u0_max']:.1e}; whole plan max {gap['plan_max']:.1e}"
    )
    print(f"tracking RMS position error {report['tracking_rms_m'] * 1e3:.2f} mm")
    nmpc = report["nmpc_step"]
    print(f"NMPC step (SQP to convergence): median {nmpc['median_ms']:.3f} ms, p99 {nmpc['p99_ms']:.3f} ms (<= 3 ms)")
    print(
        f"30 s tracking on the MuJoCo plant with recording: {report['tracking_30s_realtime_factor']:.1f}x real time"
        " (>= 20x)"
    )


if __name__ == "__main__":
    main()
