"""EDMDc fit time and peak memory against the number of samples: both should be flat per sample.

A synthetic dataset of 5-state / 2-input runs of ``--run-steps`` samples (a kinematic bicycle under random
inputs, 30 Hz) is fed to ``KoopmanEDMDc.fit`` as a generator of ``Trajectory`` objects, so nothing of size
n_samples x N is ever built: the generator hands out a fixed pool of ``POOL_RUNS`` runs, generated once
before timing, again and again under new run ids (the fit cannot tell; data generation is not timed). The
dictionary is the state plus 15 fixed nonlinear features (N = 20, defined below); the ridge is fixed (no CV).

For each size (1e4, 1e5, 1e6, 1e7 samples, up to ``--max-samples``) it prints
  - fit time (best of ``--repeats``: the machine is shared, single fits vary by up to 3x) and time per sample;
  - peak traced memory during the fit (``tracemalloc``: every Python and numpy allocation made during the
    fit, measured in a second, traced, fit so tracing does not slow the timed one);
  - growth of the process's peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``, a high-water mark,
    so sizes are run in increasing order: a flat fit shows ~0 growth after the first size).
Target (issue): 1e6 samples in under 2 s on the 2-core development machine.

    python benchmarks/edmd_fit.py [--max-samples 1e7] [--run-steps 1000] [--chunk-size 16384] [--json]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
import tracemalloc
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np

from testbed.data.trajectory import Trajectory
from testbed.koopman.edmd import KoopmanEDMDc
from testbed.koopman.settings import EDMDSettings

SIZES = (10_000, 100_000, 1_000_000, 10_000_000)
POOL_RUNS = 64
DT = 1.0 / 30.0
WHEELBASE = 0.32  # m


class BenchmarkDictionary:
    """psi(x) = [x, y, theta, v, delta, cos th, sin th, v cos th, v sin th, tan d, v tan d, v^2, d^2, v d,
    cos d, sin d, y cos th, x sin th, v^2 tan d, 1]: the state plus 15 fixed features (N = 20)."""

    feature_names: ClassVar[list[str]] = [
        *("x", "y", "theta", "v", "delta", "cos_theta", "sin_theta", "v_cos_theta", "v_sin_theta", "tan_delta"),
        *("v_tan_delta", "v2", "delta2", "v_delta", "cos_delta", "sin_delta", "y_cos_theta", "x_sin_theta"),
        *("v2_tan_delta", "one"),
    ]
    n_features = len(feature_names)

    def fit(self, x: np.ndarray) -> BenchmarkDictionary:
        return self

    def transform(self, x: np.ndarray) -> np.ndarray:
        px, py, theta, v, delta = x.T
        out = np.empty((len(x), self.n_features))
        out[:, :5] = x
        c, s, t = np.cos(theta), np.sin(theta), np.tan(delta)
        out[:, 5], out[:, 6], out[:, 7], out[:, 8], out[:, 9] = c, s, v * c, v * s, t
        out[:, 10], out[:, 11], out[:, 12], out[:, 13] = v * t, v * v, delta * delta, v * delta
        out[:, 14], out[:, 15], out[:, 16], out[:, 17] = np.cos(delta), np.sin(delta), py * c, px * s
        out[:, 18], out[:, 19] = v * v * t, 1.0
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"name": "benchmark20"}


def make_pool(run_steps: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``POOL_RUNS`` kinematic-bicycle runs (explicit Euler, vectorized over runs): (t, states, inputs)."""
    rng = np.random.default_rng(seed)
    shape = (POOL_RUNS, run_steps)
    tau = np.clip(np.cumsum(rng.normal(0, 0.05, shape), axis=1) + 0.5, 0, 1)
    delta_cmd = np.clip(np.cumsum(rng.normal(0, 0.02, shape), axis=1), -0.4, 0.4)
    v = np.zeros(shape)
    delta = np.zeros(shape)
    for k in range(1, run_steps):  # first-order speed and steering responses
        v[:, k] = v[:, k - 1] + DT * 4.0 * (3.0 * tau[:, k - 1] - v[:, k - 1])
        delta[:, k] = delta[:, k - 1] + np.clip(delta_cmd[:, k - 1] - delta[:, k - 1], -0.1, 0.1)
    omega = v * np.tan(delta) / WHEELBASE
    theta = np.concatenate([np.zeros((POOL_RUNS, 1)), np.cumsum(omega[:, :-1] * DT, axis=1)], axis=1)
    x = np.concatenate([np.zeros((POOL_RUNS, 1)), np.cumsum((v * np.cos(theta))[:, :-1] * DT, axis=1)], axis=1)
    y = np.concatenate([np.zeros((POOL_RUNS, 1)), np.cumsum((v * np.sin(theta))[:, :-1] * DT, axis=1)], axis=1)
    t = np.arange(run_steps) * DT
    pool = []
    for r in range(POOL_RUNS):
        states = np.column_stack([x[r], y[r], theta[r], v[r], omega[r], delta[r]])
        pool.append((t, states, np.column_stack([tau[r], delta_cmd[r]])))
    return pool


def runs(pool: list[tuple[np.ndarray, np.ndarray, np.ndarray]], n_samples: int) -> Iterator[Trajectory]:
    """Runs totalling ``n_samples`` samples, cycling through the pool under new run ids."""
    run_steps = len(pool[0][0])
    for k in range(n_samples // run_steps):
        t, states, inputs = pool[k % len(pool)]
        yield Trajectory(t, states, inputs, {"run_id": f"bench{k:06d}"})


def fit(pool: list, n_samples: int, chunk_size: int) -> KoopmanEDMDc:
    return KoopmanEDMDc(BenchmarkDictionary(), EDMDSettings(ridge=1e-8, chunk_size=chunk_size)).fit(
        runs(pool, n_samples)
    )


def measure(pool: list, n_samples: int, chunk_size: int, repeats: int) -> dict[str, float]:
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        model = fit(pool, n_samples, chunk_size)
        times.append(time.perf_counter() - start)
    rss_growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before  # KiB on Linux
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    fit(pool, n_samples, chunk_size)
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    start = time.perf_counter()
    for _ in runs(pool, n_samples):  # the generator alone, for reference
        pass
    generator_s = time.perf_counter() - start
    best = min(times)
    return {
        "samples": n_samples,
        "pairs": model.fit_metrics_["n_samples"],
        "fit_s": best,
        "us_per_sample": best / n_samples * 1e6,
        "tracemalloc_peak_mib": peak / 2**20,
        "max_rss_growth_mib": rss_growth / 1024,
        "generator_s": generator_s,
        "spectral_radius": model.spectral_radius(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-samples", type=float, default=1e7, help="largest size to run (default 1e7)")
    parser.add_argument("--run-steps", type=int, default=1000, help="samples per run")
    parser.add_argument("--chunk-size", type=int, default=16384, help="KoopmanEDMDc chunk_size")
    parser.add_argument("--repeats", type=int, default=3, help="timed fits per size (best kept)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    pool = make_pool(args.run_steps)
    fit(pool, 2 * args.run_steps, args.chunk_size)  # warm up (imports, BLAS threads)
    rows = []
    for n in (s for s in SIZES if s <= args.max_samples):
        rows.append(measure(pool, n, args.chunk_size, args.repeats))
        if not args.json:
            r = rows[-1]
            if len(rows) == 1:
                print(
                    f"N = {BenchmarkDictionary.n_features} features, 2 inputs, runs of {args.run_steps} samples, "
                    f"chunk_size {args.chunk_size}, ridge 1e-8 (no CV)"
                )
                print(
                    f"{'samples':>10} {'fit s':>8} {'us/sample':>10} {'tracemalloc peak MiB':>21} "
                    f"{'max RSS growth MiB':>19} {'generator s':>12}"
                )
            print(
                f"{r['samples']:>10.0e} {r['fit_s']:>8.3f} {r['us_per_sample']:>10.3f} "
                f"{r['tracemalloc_peak_mib']:>21.1f} {r['max_rss_growth_mib']:>19.1f} {r['generator_s']:>12.3f}"
            )
    result = {
        "dictionary_features": BenchmarkDictionary.n_features,
        "run_steps": args.run_steps,
        "chunk_size": args.chunk_size,
        "sizes": rows,
        "target": "1e6 samples in < 2 s",
    }
    if args.json:
        print(json.dumps(result))
    elif any(r["samples"] == 1_000_000 for r in rows):
        r = next(r for r in rows if r["samples"] == 1_000_000)
        print(f"1e6 samples: {r['fit_s']:.2f} s (target < 2 s)")


if __name__ == "__main__":
    main()
