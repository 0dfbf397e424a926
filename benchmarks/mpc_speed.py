"""Per-step time of the Koopman MPCs (testbed.control.lmpc) against the same QPs posed in CVXPY and solved by SCS,
of the bicycle NMPC, and the real-time factor of a recorded tracking run; every figure a ratio measured in this
run, its anchor named.

A closed loop of ``--steps`` steps (default 600 = 20 s at 30 Hz) on the kinematic-bicycle plant tracks a
figure eight the same plant drove (``eight`` maneuver), with H = ``--horizon`` (20). The models are ``--model
FILE`` (``testbed fit`` outputs; each file's ``inputs`` says which MPC it runs), else synthetic lifted models:
``lie-tower`` (N = 17) fitted by EDMDc on six kinematic-bicycle runs, with linear inputs (the paper's LMPC,
eq. 18-19) and with the physics-informed input map (the LTV-MPC), as ``--inputs`` says (both by default). The
LTV-MPC runs once per ``--hessian`` rule (``LMPCSettings.hessian``: exact and keep by default), every MPC warm-
starting as ``--warm-start-from`` says (``LMPCSettings.warm_start_from``: the shifted plan by default).

For each MPC it prints, over the steps (median and p99, ms):
  - the step (``Plan.solve_time_s``: lift + QP data + OSQP update + solve), from uninstrumented runs;
  - its parts, from an instrumented run (wrappers add ~1 us each);
  - the same QPs (recorded from a first run) posed once in CVXPY with Parameters (1/2 |L U|^2 + g'U, box
    bounds; L the Hessian's Cholesky factor, a Parameter when the Hessian changes) and solved by SCS with the
    same tolerances and warm starts, per solve, parameter updates included (the lift and the gradient are
    handed to it, so the comparison favours CVXPY), and once its construction plus first solve;
  - the speed-up, median CVXPY+SCS solve / median MPC step over all rounds (the MPC's loop and the SCS solves
    alternate over ``--rounds`` rounds, so that a busy spell of this shared machine slows both), and each
    round's;
  - the tracking RMS error, and for a Hessian rule other than exact its MSE relative to exact's.
Then the NMPC's step on the same loop (alternated with the others), as a ratio to CVXPY+SCS's median solve of the
first MPC's QPs and to that MPC's step, and a 30 s tracking run of a MuJoCo eight on the MuJoCo plant, recorded to
an .rrd, as simulated s per wall s, against the plant driving the reference itself (no controller, no recording),
at each of ``--tracking-horizons`` (20, the default ``LMPCSettings.horizon``, and 10, the horizon tuning chose for
every controller of Table 2, ``make run``).
Every MPC runs once per ``--solver`` (``LMPCSettings.solver``: OSQP, the default, and DAQP) on the same loop.
Targets (issue 16): the LTV-MPC >= 20x faster than CVXPY+SCS, the linear LMPC >= 40x, the 30 s tracking run >= 60x
real time.

    python benchmarks/mpc_speed.py [--inputs both|linear|bilinear] [--model FILE ...] [--hessian exact,keep]
        [--solver osqp,daqp]
        [--warm-start-from plan|unconstrained] [--steps 600] [--rounds 5] [--tracking-horizons 20,10] [--json]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.linalg

from testbed import KinematicBicyclePlant, MujocoPlant, make_maneuver, simulate
from testbed.control.closed_loop import replay_reference, run_closed_loop
from testbed.control.lmpc import SOLVED, KoopmanLMPC, LMPCSettings
from testbed.control.nmpc import BicycleNMPC
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.lifting.registry import make_dictionary
from testbed.koopman.settings import EDMDSettings
from testbed.koopman.snapshots import lift_state
from testbed.outputs.rerun.recording import RunRecorder

TRAINING = (
    ("skidpad", {"delta": 0.2, "tau": 0.4}),
    ("skidpad", {"delta": 0.45, "tau": 0.8, "direction": "cw"}),
    ("slalom", {"tau": 0.6}),
    ("slalom", {"tau": 0.3, "delta": 0.5}),
    ("eight", {"tau": 0.4}),
    ("straight", {"tau": 0.9}),
)
TARGETS = {"linear": 40.0, "bilinear": 20.0, "generic": 20.0}
"""The speed-up over CVXPY+SCS the issue asks of each MPC."""


def synthetic_model(inputs: str) -> KoopmanEDMDc:
    """``lie-tower`` (N = 17) fitted on six 10 s kinematic-bicycle runs."""
    plant = KinematicBicyclePlant()
    runs = [simulate(plant, make_maneuver(n, p), duration_s=10, run_id=f"r{i}") for i, (n, p) in enumerate(TRAINING)]
    return KoopmanEDMDc(make_dictionary("lie-tower"), EDMDSettings(ridge=1e-8, inputs=inputs)).fit(runs)


def closed_loop(controller: Any, target: np.ndarray, each: Callable | None = None) -> dict[str, np.ndarray]:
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
    """Per-step time of the lift, the solver's update + warm start, the solve and the rest (the QP data)."""
    controller = KoopmanLMPC(copy.deepcopy(model), settings)
    calls: dict[str, list[float]] = defaultdict(list)

    def timed(obj: Any, method: str) -> Callable[[], None]:
        original = getattr(obj, method)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            result = original(*args, **kwargs)
            calls[method].append(time.perf_counter() - start)
            return result

        setattr(obj, method, wrapper)  # on the instance (or module): each step calls each once
        return lambda: setattr(obj, method, original)

    timed(controller, "_lift")  # the controller's lift of the measured state (the model's lift_one)
    for method in ("update", "warm_start", "solve"):
        timed(controller.backend, method)
    total = closed_loop(controller, target)["total"]
    warm = calls["warm_start"] or np.zeros(len(calls["update"]))  # a solver that keeps its own working set takes none
    parts = {"lift": np.array(calls["_lift"]), "update": np.add(calls["update"], warm)}
    parts["solve"] = np.array(calls["solve"])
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


@dataclasses.dataclass
class Case:
    """One MPC measured: its label, model, settings and what the rounds gather."""

    label: str
    model: Any
    settings: LMPCSettings
    scs: CvxpyScs | None = None
    steps: list[np.ndarray] = dataclasses.field(default_factory=list)
    solves: list[np.ndarray] = dataclasses.field(default_factory=list)
    rounds: list[float] = dataclasses.field(default_factory=list)
    last: dict[str, Any] = dataclasses.field(default_factory=dict)


def cases(args: argparse.Namespace) -> list[Case]:
    """The MPCs to measure: one per model and ``--solver``, an LTV-MPC also once per ``--hessian`` rule."""
    if args.model:
        models = [(path, KoopmanEDMDc.load(path)) for path in args.model]
    else:
        kinds = ("linear", "bilinear") if args.inputs == "both" else (args.inputs,)
        models = [(f"synthetic lie-tower ({kind})", synthetic_model(kind)) for kind in kinds]
    out = []
    for name, model in models:
        for solver in args.solver.split(","):
            settings = LMPCSettings(horizon=args.horizon, warm_start_from=args.warm_start_from, solver=solver)
            warm = f"warm start from {args.warm_start_from}" if solver == "osqp" else "its previous working set"
            if model.inputs == "linear":
                out.append(Case(f"LMPC, {name}, {solver}, {warm}", model, settings))
                continue
            for rule in args.hessian.split(","):
                chosen = dataclasses.replace(settings, hessian=rule)
                out.append(Case(f"LTV-MPC, {name}, {solver}, hessian={rule}, {warm}", model, chosen))
    return out


def tracking(model: Any, settings: LMPCSettings, rounds: int = 3) -> dict[str, float]:
    """A 30 s LMPC tracking run of a MuJoCo eight on the MuJoCo plant, recorded to an .rrd; the plant driving that
    reference itself; and the same closed loop and recorder with no controller (the reference's inputs replayed:
    what the loop and the recording cost), alternated over ``rounds`` rounds: the median real-time factors
    (simulated s per wall s)."""
    rtf: dict[str, list[float]] = {"tracking": [], "plant": [], "loop": []}
    with tempfile.TemporaryDirectory() as folder:
        for k in range(rounds):
            start = time.perf_counter()
            reference = simulate(MujocoPlant(), make_maneuver("eight", {"tau": 0.8}), duration_s=30.0, seed=1)
            rtf["plant"].append(30.0 / (time.perf_counter() - start))
            for name in ("tracking", "loop"):
                start = time.perf_counter()
                path = Path(folder) / f"{name}{k}.rrd"
                with RunRecorder(path, run_id="bench", reference_xy=reference.states[:, :2]) as recorder:
                    if name == "tracking":
                        run_closed_loop(MujocoPlant(), KoopmanLMPC(model, settings), reference, recorder=recorder)
                    else:
                        replay_reference(MujocoPlant(), reference, recorder=recorder)
                rtf[name].append(30.0 / (time.perf_counter() - start))
    return {name: float(np.median(values)) for name, values in rtf.items()}


def stats(values: np.ndarray) -> dict[str, float]:
    return {"median_ms": float(np.median(values) * 1e3), "p99_ms": float(np.percentile(values, 99) * 1e3)}


def report_case(case: Case, exact_mse: float | None) -> dict[str, Any]:
    steps, solves, last = np.concatenate(case.steps), np.concatenate(case.solves), case.last
    gap, mse = last["scs"]["input_gap"], float(np.mean(last["loop"]["error"] ** 2))
    iterations = last["loop"]["iterations"]
    return {
        "label": case.label,
        "N": int(case.model.A_.shape[0]),
        "inputs": case.model.inputs,
        "target_speedup": TARGETS[case.model.inputs],
        "step": stats(steps),
        "parts": {key: stats(value) for key, value in last["parts"].items()},
        "cvxpy_scs_solve": stats(solves),
        "cvxpy_construction_and_first_solve_ms": case.scs.construction_s * 1e3,
        "speedup_median": float(np.median(solves) / np.median(steps)),
        "speedup_per_round": case.rounds,
        "solver_iterations": {"median": float(np.median(iterations)), "max": int(iterations.max())},
        "solved": int(last["loop"]["solved"].sum()),
        "steps": len(last["loop"]["total"]),
        "hessian_updates": last["updates"],
        "scs_optimal": last["scs"]["optimal"],
        "input_gap": {"u0_median": float(np.median(gap[:, :2].max(axis=1))), "u0_max": float(gap[:, :2].max())},
        "tracking_rms_mm": float(np.sqrt(mse) * 1e3),
        "mse_relative_to_exact": None if exact_mse is None else mse / exact_mse - 1.0,
    }


def print_case(r: dict[str, Any]) -> None:
    print(f"{r['label']}: N = {r['N']}, {r['steps']} steps")
    print(f"  {'':36s}{'median ms':>11s}{'p99 ms':>10s}")
    rows = [("step (lift+QP data+update+solve)", r["step"])]
    rows += [(f"  {key}", value) for key, value in r["parts"].items()]
    rows += [("CVXPY+SCS solve, same QPs", r["cvxpy_scs_solve"])]
    for label, value in rows:
        print(f"  {label:36s}{value['median_ms']:11.3f}{value['p99_ms']:10.3f}")
    per_round = ", ".join(f"{x:.1f}" for x in r["speedup_per_round"])
    print(
        f"  speed-up over CVXPY+SCS (its median solve / the MPC's median step): {r['speedup_median']:.1f}x "
        f"(target >= {r['target_speedup']:.0f}x); per round {per_round}"
    )
    iters, gap = r["solver_iterations"], r["input_gap"]
    print(
        f"  solver iterations median {iters['median']:.0f}, max {iters['max']}; solved {r['solved']}/{r['steps']}; "
        f"Hessian updates {r['hessian_updates']}; SCS optimal {r['scs_optimal']}/{r['steps']}; "
        f"|u0_mpc - u0_scs| median {gap['u0_median']:.1e}, max {gap['u0_max']:.1e}"
    )
    relative = r["mse_relative_to_exact"]
    vs = "" if relative is None else f"; MSE {relative:+.2e} relative to hessian=exact's"
    print(f"  tracking RMS position error {r['tracking_rms_mm']:.3f} mm{vs}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", help="a model file (.npz); repeat for more; default: synthetic")
    parser.add_argument("--inputs", choices=("both", "linear", "bilinear"), default="both", help="synthetic models")
    parser.add_argument("--hessian", default="exact,keep", help="the LTV-MPC's Hessian rules, comma list")
    parser.add_argument("--solver", default="osqp,daqp", help="the QP solvers (LMPCSettings.solver), comma list")
    parser.add_argument("--warm-start-from", choices=("plan", "unconstrained"), default="plan")
    parser.add_argument("--steps", type=int, default=600, help="closed-loop steps")
    parser.add_argument("--horizon", type=int, default=20, help="MPC horizon H")
    parser.add_argument(
        "--tracking-horizons",
        default="20,10",
        help="horizons of the 30 s tracking runs, comma list (10: the one tuning chose for Table 2's LTV-MPC)",
    )
    parser.add_argument("--rounds", type=int, default=5, help="alternated measurement rounds")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    try:
        horizons = [int(h) for h in args.tracking_horizons.split(",")]
    except ValueError:
        parser.error(f"--tracking-horizons must be a comma list of integers, got {args.tracking_horizons!r}")
    if any(h < 1 for h in horizons):
        parser.error(f"--tracking-horizons must be >= 1, got {args.tracking_horizons!r}")
    eight = make_maneuver("eight", {"tau": 0.6, "laps": 3.0})
    target = lift_state(simulate(KinematicBicyclePlant(), eight, duration_s=(args.steps + 1) / 30).states)
    measured = cases(args)
    for case in measured:
        KoopmanLMPC(case.model, case.settings).step(lift_state(np.zeros(6)), target[1 : 1 + args.horizon, :4])
        case.scs = CvxpyScs(record_qps(case.model, case.settings, target), case.settings)
    nmpc_steps = []
    for _ in range(args.rounds):  # alternated, so that a busy spell of the machine slows all
        for case in measured:
            controller = KoopmanLMPC(case.model, case.settings)
            loop = closed_loop(controller, target)
            scs = case.scs.run(loop["inputs"])
            case.steps.append(loop["total"])
            case.solves.append(scs["per_solve"])
            case.rounds.append(float(np.median(scs["per_solve"]) / np.median(loop["total"])))
            case.last = {"loop": loop, "scs": scs, "updates": controller.hessian.updates}
        nmpc_steps.append(closed_loop(BicycleNMPC(), target)["total"])
    exact_mse = {}
    for case in measured:
        case.last["parts"] = instrumented_parts(case.model, case.settings, target)
        if case.settings.hessian == "exact":
            exact_mse[id(case.model)] = float(np.mean(case.last["loop"]["error"] ** 2))
    reports = [report_case(c, None if c.settings.hessian == "exact" else exact_mse.get(id(c.model))) for c in measured]
    anchor = next((c for c in measured if c.model.inputs != "linear"), measured[0])  # Table 2's LTV-MPC
    nmpc = np.concatenate(nmpc_steps)
    tracked = [c for c in measured if c.model.inputs != "linear" and c.settings.hessian == "exact"] or [anchor]
    summary = {
        "anchor": anchor.label,
        "nmpc_step": stats(nmpc),
        "nmpc_vs_cvxpy_scs": float(np.median(np.concatenate(anchor.solves)) / np.median(nmpc)),
        "nmpc_vs_mpc": float(np.median(nmpc) / np.median(np.concatenate(anchor.steps))),
        "tracking_30s": [
            {
                "label": f"{c.label}, H = {h}",
                "horizon": h,
                **tracking(c.model, dataclasses.replace(c.settings, horizon=h)),
            }
            for c in tracked
            for h in horizons
        ],
    }
    if args.json:
        print(json.dumps({"horizon": args.horizon, "rounds": args.rounds, "mpcs": reports, **summary}, indent=2))
        return
    print(f"H = {args.horizon}, {args.rounds} rounds; every ratio is of medians measured in this run")
    for r in reports:
        print_case(r)
    s, nmpc = summary, summary["nmpc_step"]
    print(f"NMPC (kinematic bicycle, SQP to convergence): median {nmpc['median_ms']:.3f}, p99 {nmpc['p99_ms']:.3f} ms")
    print(
        f"  CVXPY+SCS's median solve of the QPs of {s['anchor']} / the NMPC's median step: "
        f"{s['nmpc_vs_cvxpy_scs']:.2f}x; the NMPC's / that MPC's median step: {s['nmpc_vs_mpc']:.1f}x"
    )
    for run in s["tracking_30s"]:
        rtf, plant = run["tracking"], run["plant"]
        print(f"30 s tracking on the MuJoCo plant, recorded to .rrd, {run['label']}:")
        print(
            f"  {rtf:.1f}x real time (simulated s / wall s; target >= 60x); the plant driving the reference itself "
            f"{plant:.1f}x; tracking / plant {rtf / plant:.2f}; the loop and recorder without a controller "
            f"{run['loop']:.1f}x"
        )


if __name__ == "__main__":
    main()
