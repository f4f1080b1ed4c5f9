"""Benchmark: grey-box fitting with sysid.fit against the tools a user would pick instead.

One synthetic dataset (``quanser2010``, PRBS, 4096-count encoders and 1e-4 rad noise), the
same model for every tool (the linear flexible joint, free Ks, Jl, Km, Kt in log and the
initial state), the same start (×0.7, ×1.5, ×1.3, ×0.8 of the truth):

- ``sysid.fit`` (exact ZOH model, and the nonlinear ODE model), compile time apart;
- scipy ``least_squares(method="lm")`` over an exact-ZOH simulation in numpy (``expm``
  and a loop): the strongest fit a user writes by hand;
- scipy ``least_squares`` (trust-region reflective, finite-difference Jacobian with a
  1e-6 relative step, tolerances 1e-12) over
  ``solve_ivp`` (RK45, ``max_step`` = dt so no input switch is skipped);
- jax-sysid 1.1's continuous-time model (L-BFGS through diffrax, Tsit5 at dt). jax-sysid
  pins jax ≤ 0.4.31, so it runs in its own interpreter (``--jax-sysid-python``, a venv with
  ``pip install jax-sysid`` and this package), timed inside that process in the same run.

Each tool's wall time to its own convergence and final worst parameter error are reported,
and the speed ratio to sysid. Then the robustness: the fraction of random starts (log-uniform
×0.5 … ×2 per parameter) that reach ≤ 1 % error, a Monte Carlo of the 95 % interval coverage
over seeded noisy datasets (both fitted in one ``sysid.fit_batch``), and the batch against a
Python loop of warm single fits of the same datasets.

    python experiments/bench_fit.py [--quick] [--samples N] [--jax-sysid-python PATH] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sysid  # noqa: E402

FREE = ("Ks", "Jl", "Km", "Kt")
START = (0.7, 1.5, 1.3, 0.8)
DT = 0.002
COUNT = 2 * np.pi / 4096


def dataset(samples: int, *, noise: float = 1e-4, seed: int = 0, quantize: bool = True):
    truth = sysid.load_params("quanser2010")
    u = sysid.signals.prbs(samples, DT, amplitude=1.0, seed=3, bit_time=0.05)
    traj = sysid.simulate(truth, u, dt=DT)
    rng = np.random.default_rng(seed)

    def measure(angle):
        noisy = np.asarray(angle) + noise * rng.standard_normal(samples)
        return np.round(noisy / COUNT) * COUNT if quantize else noisy

    return truth, SimpleNamespace(u=np.asarray(u), theta=measure(traj.theta),
                                  alpha=measure(traj.alpha), dt=DT)


def worst_error(values: dict[str, float], truth) -> float:
    return max(abs(values[name] / float(getattr(truth, name)) - 1) for name in FREE)


def start_params(truth, factors=START):
    return truth.replace(**{n: float(getattr(truth, n)) * f for n, f in zip(FREE, factors,
                                                                            strict=True)})


def bench_sysid(truth, record, method: str, **options) -> dict:
    start = start_params(truth)
    first = time.perf_counter()
    sysid.fit(record, start, method=method, **options)
    first = time.perf_counter() - first
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        result = sysid.fit(record, start, method=method, **options)
        runs.append(time.perf_counter() - t0)
    values = {n: float(getattr(result.params, n)) for n in FREE}
    return {"seconds": min(runs), "compile_seconds": first - min(runs),
            "error": worst_error(values, truth), "iterations": result.iterations}


def bench_scipy(truth, record) -> dict:
    from scipy.integrate import solve_ivp
    from scipy.optimize import least_squares

    y = np.stack([record.theta, record.alpha])
    scale = y.std(axis=1, keepdims=True)
    n = y.shape[1]
    t = np.arange(n) * DT

    def residuals(z):
        params = truth.replace(**{name: math.exp(v) for name, v in zip(FREE, z[:4],
                                                                      strict=True)})
        model = sysid.linear_model(params)
        a, b = np.asarray(model.A), np.asarray(model.B).ravel()

        def rhs(time_, x):
            k = min(int(time_ / DT + 1e-9), n - 1)
            return a @ x + b * record.u[k]

        sol = solve_ivp(rhs, (0.0, t[-1]), z[4:], t_eval=t, max_step=DT, rtol=1e-8,
                        atol=1e-10)
        return ((sol.y[:2] - y) / scale).ravel()

    start = start_params(truth)
    z0 = np.concatenate([np.log([float(getattr(start, n)) for n in FREE]),
                         [y[0, 0], y[1, 0], 0.0, 0.0]])
    t0 = time.perf_counter()
    # The defaults stop far from the optimum here (finite differences of an adaptive solver
    # are noisy); a relative step of 1e-6 and tight tolerances are what it takes.
    solution = least_squares(residuals, z0, method="trf", diff_step=1e-6, ftol=1e-12,
                             xtol=1e-12, gtol=1e-12)
    seconds = time.perf_counter() - t0
    values = {name: math.exp(v) for name, v in zip(FREE, solution.x[:4], strict=True)}
    return {"seconds": seconds, "compile_seconds": 0.0, "error": worst_error(values, truth),
            "iterations": int(solution.nfev)}


def bench_scipy_lm(truth, record) -> dict:
    """scipy ``least_squares(method="lm")`` (MINPACK, forward-difference Jacobian) over an
    exact-ZOH simulation written in numpy: the discretisation by one ``expm`` per call and a
    plain loop over the samples. The log starts at rest, so the initial state is held at 0."""
    from scipy.linalg import expm
    from scipy.optimize import least_squares

    y = np.stack([record.theta, record.alpha])
    scale = y.std(axis=1, keepdims=True)
    u = np.asarray(record.u, dtype=float)
    # MODEL.md's A and B from sysid, compiled once so that each call costs tens of µs (as a
    # hand-written numpy A would), not the first-call compilation of eager JAX operations
    linear = jax.jit(lambda p: (sysid.linear_model(p).A, sysid.linear_model(p).B))

    def residuals(z):
        params = truth.replace(**{name: math.exp(v) for name, v in zip(FREE, z, strict=True)})
        a, b = (np.asarray(m) for m in linear(params))
        b = b.reshape(-1, 1)
        block = np.zeros((5, 5))
        block[:4, :4], block[:4, 4:] = a * DT, b * DT
        phi = expm(block)
        ad, drive = phi[:4, :4], np.outer(u, phi[:4, 4])
        x = np.zeros(4)
        angles = np.empty((u.size, 2))
        for k in range(u.size):
            angles[k] = x[:2]
            x = ad @ x + drive[k]
        return ((angles.T - y) / scale).ravel()

    start = start_params(truth)
    z0 = np.log([float(getattr(start, n)) for n in FREE])
    residuals(z0)  # compile the linear model
    seconds = math.inf
    for _ in range(3):  # best of 3, as the sysid rows take the best of 5
        t0 = time.perf_counter()
        solution = least_squares(residuals, z0, method="lm", xtol=1e-12, ftol=1e-12,
                                 gtol=1e-12)
        seconds = min(seconds, time.perf_counter() - t0)
    values = {name: math.exp(v) for name, v in zip(FREE, solution.x, strict=True)}
    return {"seconds": seconds, "compile_seconds": 0.0, "error": worst_error(values, truth),
            "iterations": int(solution.nfev)}


def jax_sysid_worker(path: str) -> None:
    """Run inside the jax-sysid interpreter: fit the dataset in ``path`` and print JSON."""
    import diffrax
    import jax.numpy as jnp
    from jax_sysid.models import CTModel

    blob = np.load(path)
    truth = sysid.load_params("quanser2010")
    y = np.stack([blob["theta"], blob["alpha"]]).T
    scale = y.std(axis=0)
    n = y.shape[0]
    t = np.arange(n) * DT

    def state_fcn(x, u, time_, params):
        model = sysid.linear_model(truth.replace(
            **{name: jnp.exp(params[0][i]) for i, name in enumerate(FREE)}))
        return model.A @ x + model.B[:, 0] * u[0]

    def output_fcn(x, u, time_, params):
        return x[:2] / scale

    start = start_params(truth)

    def build():
        model = CTModel(4, 2, 1, state_fcn=state_fcn, output_fcn=output_fcn)
        model.integration_options(ode_solver=diffrax.Tsit5(), dt0=DT)
        model.init(params=[jnp.log(jnp.array([float(getattr(start, n)) for n in FREE]))],
                   x0=jnp.array([y[0, 0], y[1, 0], 0.0, 0.0]))
        model.loss(rho_x0=1e-8, rho_th=0.0, train_x0=True)
        model.optimization(adam_epochs=0, lbfgs_epochs=2000, iprint=-1)
        return model

    timings = []
    for _ in range(2):  # the first fit includes compilation
        model = build()
        t0 = time.perf_counter()
        model.fit(y / scale, blob["u"][:, None], t)
        timings.append(time.perf_counter() - t0)
    values = {name: float(math.exp(model.params[0][i])) for i, name in enumerate(FREE)}
    print(json.dumps({"seconds": timings[-1], "compile_seconds": timings[0] - timings[-1],
                      "error": worst_error(values, truth), "iterations": None}))


def bench_jax_sysid(python: str, record) -> dict | None:
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "data.npz")
        np.savez(path, u=record.u, theta=record.theta, alpha=record.alpha)
        done = subprocess.run([python, __file__, "--jax-sysid-worker", path],
                              capture_output=True, text=True, timeout=3600)
    if done.returncode != 0:
        print(f"jax-sysid run failed:\n{done.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(done.stdout.strip().splitlines()[-1])


def random_starts(truth, record, count: int, seed: int = 1) -> dict:
    """The fraction of ``count`` log-uniform ×0.5 … ×2 starts that ``sysid.fit_batch`` (all
    starts at once, Levenberg–Marquardt from each) brings to ≤ 1 % error."""
    rng = np.random.default_rng(seed)
    factors = np.exp(rng.uniform(math.log(0.5), math.log(2.0), (count, len(FREE))))
    starts = [start_params(truth, row) for row in factors]
    t0 = time.perf_counter()
    batch = sysid.fit_batch(record, starts, free=FREE)
    seconds = time.perf_counter() - t0
    errors = np.max(np.abs(batch.values / np.array([float(getattr(truth, n)) for n in FREE])
                           - 1), axis=1)
    return {"starts": count, "converged_fraction": float(np.mean(batch.ok & (errors <= 0.01))),
            "seconds": seconds}


def coverage(samples: int, count: int) -> dict:
    """Coverage of the 95 % intervals over ``count`` seeded datasets, all fitted in one
    ``sysid.fit_batch``."""
    truth = sysid.load_params("quanser2010")
    records = [dataset(samples, noise=1e-3, seed=1000 + seed, quantize=False)[1]
               for seed in range(count)]
    batch = sysid.fit_batch(records, start_params(truth, (0.8, 1.2, 1.0, 1.0)), free=FREE)
    true = np.array([float(getattr(truth, n)) for n in FREE])
    inside = (batch.ci95[:, :, 0] <= true) & (true <= batch.ci95[:, :, 1])
    return {"datasets": count, "noise_rad": 1e-3,
            "coverage": {name: float(inside[:, i].mean()) for i, name in enumerate(FREE)}}


def batch_speed(samples: int, count: int) -> dict:
    """``count`` datasets fitted by one ``sysid.fit_batch`` against a Python loop of warm
    single fits (defaults, as the batch: no Adam warm start; and with 30 Adam steps first),
    same run."""
    truth = sysid.load_params("quanser2010")
    records = [dataset(samples, noise=1e-3, seed=2000 + seed, quantize=False)[1]
               for seed in range(count)]
    start = start_params(truth, (0.8, 1.2, 1.0, 1.0))
    sysid.fit_batch(records, start, free=FREE)  # compile
    t0 = time.perf_counter()
    sysid.fit_batch(records, start, free=FREE)
    batch = time.perf_counter() - t0
    loops = {}
    for label, options in (("default", {}), ("30 Adam steps first", {"warm_start_steps": 30})):
        sysid.fit(records[0], start, free=FREE, **options)  # compile
        t0 = time.perf_counter()
        for record in records:
            sysid.fit(record, start, free=FREE, **options)
        loops[label] = time.perf_counter() - t0
    return {"datasets": count, "batch_seconds": batch, "loop_seconds": loops}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="short record, few repeats")
    parser.add_argument("--jax-sysid-python", metavar="PATH",
                        help="interpreter of a venv with jax-sysid and sysid installed")
    parser.add_argument("--jax-sysid-worker", metavar="NPZ", help=argparse.SUPPRESS)
    parser.add_argument("--samples", type=int, help="record length (default 4000; --quick 1000)")
    parser.add_argument("--starts", type=int, default=100, help="random starts (default 100)")
    parser.add_argument("--monte-carlo", type=int, default=200,
                        help="datasets for the coverage check (default 200)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    if args.jax_sysid_worker:
        jax_sysid_worker(args.jax_sysid_worker)
        return 0
    samples = args.samples or (1000 if args.quick else 4000)
    starts = 10 if args.quick else args.starts
    datasets = 20 if args.quick else args.monte_carlo
    truth, record = dataset(samples)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"record {samples} samples at {DT * 1e3:g} ms")
    rows = {"sysid zoh": bench_sysid(truth, record, "zoh"),
            "sysid zoh, 30 Adam steps first": bench_sysid(truth, record, "zoh",
                                                          warm_start_steps=30),
            "sysid ode": bench_sysid(truth, record, "ode"),
            "scipy least_squares (lm) + numpy ZOH": bench_scipy_lm(truth, record),
            "scipy least_squares + solve_ivp": bench_scipy(truth, record)}
    if args.jax_sysid_python:
        outcome = bench_jax_sysid(args.jax_sysid_python, record)
        if outcome is not None:
            rows["jax-sysid CTModel (L-BFGS)"] = outcome
    else:
        print("jax-sysid: skipped (pass --jax-sysid-python)")
    base = rows["sysid zoh"]["seconds"]
    print(f"{'tool':<34} {'seconds':>9} {'compile s':>10} {'worst error':>12} {'× sysid':>8}")
    for name, row in rows.items():
        print(f"{name:<34} {row['seconds']:9.3f} {row['compile_seconds']:10.2f} "
              f"{100 * row['error']:11.4f}% {row['seconds'] / base:8.1f}")
    robust = random_starts(truth, record, starts)
    print(f"random starts ×0.5…×2: {100 * robust['converged_fraction']:.0f} % of "
          f"{robust['starts']} reach ≤ 1 % error (all in one fit_batch, its compile "
          f"included: {robust['seconds']:.2f} s)")
    speed = batch_speed(samples, datasets)
    print(f"{speed['datasets']} datasets in one fit_batch: {speed['batch_seconds']:.2f} s; a loop "
          "of warm sysid.fit: " + ", ".join(
              f"{label} {sec:.2f} s ({sec / speed['batch_seconds']:.1f}×)"
              for label, sec in speed["loop_seconds"].items()))
    cover = coverage(samples, datasets)
    print(f"95 % interval coverage over {cover['datasets']} datasets (noise 1e-3 rad): "
          + ", ".join(f"{n} {100 * v:.1f} %" for n, v in cover["coverage"].items()))
    if args.json:
        args.json.write_text(json.dumps({"samples": samples, "tools": rows,
                                         "random_starts": robust, "coverage": cover,
                                         "batch": speed},
                                        indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
