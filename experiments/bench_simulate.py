"""Benchmark of ``sysid.simulate`` against the tools a user would otherwise pick.

Run::

    /work/venv/bin/python experiments/bench_simulate.py [--quick] [--json FILE]

What is measured
----------------
Throughput of ``sysid.simulate`` in trajectory-steps per second, for B trajectories of N steps
at dt = 2 ms (full: B in {1, 64, 1024, 16384}, N = 5000; ``--quick``: B in {1, 64}, N = 1000):

- ``method="zoh"`` on ``quanser2010`` (exact ZOH of the linear model);
- ``method="ode"`` on ``thesis_vertical`` (nonlinear, gravity m g h sin(θ+α), with the
  default rtol/atol of ``simulate``, read from its signature and printed in the header).

Every batch has per-trajectory inputs (a seeded PRBS-like ±0.5 V square wave whose sign is
redrawn every 20 samples) and per-trajectory parameters (Ks scaled by a factor drawn
uniformly in [0.8, 1.2], an array of shape (B,)), from x0 = [0, 0.3, 0, 0]. Trajectory 0 of
every batch has the nominal Ks and the same input, so it is checked against the references.
Our time per call is the best (minimum) wall time of several calls of ``simulate`` on inputs
already on the device, each ended by ``jax.block_until_ready``; the first call (compile + run)
is reported separately. The references are re-timed after each of our cases, and the speedups
use the best (minimum) reference time of the run (the speedup against the reference timed
next to each case is in the JSON). A case whose estimated call time (scaled from the previous
B) exceeds ``--max-call-s`` (60 s) is skipped and reported with the reason.

References, timed per trajectory in the same run (neither can batch):

- python-control: ``control.c2d(control.ss(A, B, C, D), dt, "zoh")`` of the continuous model
  of ``sysid.linear_model`` and then ``control.forced_response`` of the discrete system, which
  runs ``scipy.signal.dlsim``, i.e. exactly x_{k+1} = Ad x_k + Bd u_k, our ZOH recursion.
  (``forced_response`` of the *continuous* system is not used: it interpolates the input
  linearly between samples, a first-order hold, which is a different problem.) The time of
  ss + c2d + forced_response is taken per trajectory (the parameters differ per trajectory),
  on a handful of trajectories of N steps.
- scipy ``solve_ivp`` (RK45 and DOP853, rtol 1e-8, atol 1e-10) of the same vector field,
  written here in plain Python from MODEL.md §2, restarted at every sample boundary with the
  sample's voltage held (the same problem as our ``"ode"``). It is slow, so it is timed on
  ``--ivp-samples`` samples of trajectory 0 and the per-step time is extrapolated to N steps;
  the faster of the two methods is the reference.

Accuracy: the max abs state error (all four states, all samples) of our ``"ode"`` trajectory 0
against solve_ivp DOP853 rtol 1e-12, atol 1e-14 restarted each sample, on the full N samples;
that reference is itself cross-checked against the same solver with max_step = dt/10 on its
first min(N, 1000) samples.

Reduced cases: ``sysid.simulate_reduce`` computing two statistics per trajectory (the peak
|tip| and the RMS of the first output named) from all three outputs or from the tip alone,
against ``simulate`` followed by the same jitted reduction, at B in {1024, 16384} for zoh
and 1024 for ode (``--quick``: 64), each against the reference per trajectory.

Gradients: ``jax.jit(jax.grad(loss))`` with loss = Σ (θ − θ*)² + (α − α*)² over a fixed target,
taken with respect to every parameter field (Ks batched), against ``jax.jit(loss)`` forward,
for B in {1, 64} (and 1024 for zoh); compile time is excluded (one warm-up call).

The header also names the git commit of the ``sysid`` code measured (and whether ``sysid/``
had uncommitted changes), since the simulator is under development.

Memory: XLA's compiled-program peak estimate (``memory_analysis().peak_memory_in_bytes``) of
one ``simulate`` call, and the process's peak RSS at the end.

The project's targets are printed next to the measured ratios with PASS/MISS. Timings on a
shared machine are noisy: the minimum over repeats is reported.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

DT = 0.002
X0 = (0.0, 0.3, 0.0, 0.0)
LEVEL = 0.5
HOLD = 20
KS_SPREAD = 0.2
SEED = 20240607
IVP_TOL = {"rtol": 1e-8, "atol": 1e-10}
REF_TOL = {"rtol": 1e-12, "atol": 1e-14}
TARGET_ZOH_SPEEDUP = 300.0
TARGET_ODE_SPEEDUP = 1000.0
TARGET_REDUCED_SPEEDUP = 600.0
TARGET_ODE_ERROR = 1e-6
TARGET_GRAD_RATIO = 5.0
TARGET_BATCH = 1024
SETS = {"zoh": "quanser2010", "ode": "thesis_vertical"}
TIMING = {"budget_s": 3.0}
"""Seconds of repeats per timed case (after the minimum count); ``--quick`` lowers it."""


# --- machine and inputs ---------------------------------------------------------------------


def code_version() -> str:
    """Short git commit of the checkout holding ``sysid`` (+ "-dirty" if sysid/ is modified)."""
    import sysid

    root = os.path.dirname(os.path.dirname(os.path.abspath(sysid.__file__)))

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True,
                              check=True, timeout=10).stdout.strip()

    try:
        commit = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--", "sysid")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


def simulate_defaults() -> dict:
    """The default keyword values of ``sysid.simulate`` that the benchmark relies on."""
    import sysid

    signature = inspect.signature(sysid.simulate)
    return {name: signature.parameters[name].default for name in ("rtol", "atol", "max_steps")
            if name in signature.parameters}


def machine_info() -> dict:
    """CPU model, core counts, library versions and the measured code's version."""
    import control
    import diffrax
    import jax
    import scipy

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "float64": bool(jax.config.jax_enable_x64),
        "diffrax": diffrax.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "control": control.__version__,
        "sysid_commit": code_version(),
        "simulate_defaults": simulate_defaults(),
    }


def prbs(rng: np.random.Generator, batch: int, n: int) -> np.ndarray:
    """(batch, n) voltages: ±LEVEL square waves whose sign is redrawn every HOLD samples."""
    signs = rng.choice([-LEVEL, LEVEL], size=(batch, -(-n // HOLD)))
    return np.repeat(signs, HOLD, axis=1)[:, :n]


def make_batch(batch: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-trajectory inputs (batch, n) and Ks scale factors (batch,); trajectory 0 nominal."""
    u0 = prbs(np.random.default_rng(SEED), 1, n)
    rng = np.random.default_rng(SEED + batch)
    u = np.concatenate([u0, prbs(rng, batch - 1, n)]) if batch > 1 else u0
    scale = 1.0 + KS_SPREAD * rng.uniform(-1.0, 1.0, batch)
    scale[0] = 1.0
    return u, scale


def batched_params(name: str, scale: np.ndarray):
    """The named set as float64 arrays, with Ks of shape (B,) = nominal × scale."""
    import jax.numpy as jnp

    import sysid

    base = sysid.NAMED_SETS[name]
    fields = {k: jnp.asarray(v, jnp.float64) for k, v in base.to_dict().items()}
    fields["Ks"] = jnp.asarray(base.Ks * scale, jnp.float64)
    return sysid.Params(**fields)


# --- timing ---------------------------------------------------------------------------------


def best_time(
    fn: Callable[[], object], *, min_repeats: int = 3, max_repeats: int = 20,
    budget_s: float | None = None,
) -> dict:
    """First-call time and the best of >= min_repeats further calls (until budget_s is spent)."""
    budget_s = TIMING["budget_s"] if budget_s is None else budget_s
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times: list[float] = []
    spent = 0.0
    while len(times) < max_repeats and (len(times) < min_repeats or spent < budget_s):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
        spent += times[-1]
        if times[-1] > 10.0 and len(times) >= 2:
            break
    return {"first_s": first, "best_s": min(times), "median_s": float(np.median(times)),
            "repeats": len(times)}


def mem_available_bytes() -> float:
    """MemAvailable from /proc/meminfo (inf if unknown)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return math.inf


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far [MB]."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# --- our simulator --------------------------------------------------------------------------


def run_ours(method: str, batch: int, n: int, *, memory: bool) -> tuple[dict, np.ndarray]:
    """Time ``sysid.simulate`` on one batch; returns the record and trajectory 0's states."""
    import jax
    import jax.numpy as jnp

    import sysid

    u_np, scale = make_batch(batch, n)
    params = batched_params(SETS[method], scale)
    u = jnp.asarray(u_np)
    x0 = jnp.asarray(X0)

    def call():
        return jax.block_until_ready(sysid.simulate(params, u, dt=DT, x0=x0, method=method).x)

    timing = best_time(call)
    x_traj0 = np.asarray(call()[0])
    # The floor: a kernel that only writes an array of the states' shape, timed next to us.
    write = jax.jit(lambda value: jnp.full((batch, n, len(X0)), value))
    floor = best_time(lambda: jax.block_until_ready(write(jnp.float64(1.0))))["best_s"]
    record = {"method": method, "set": SETS[method], "batch": batch, "n": n, **timing,
              "traj_steps_per_s": batch * n / timing["best_s"], "write_floor_s": floor,
              "times_write_floor": timing["best_s"] / floor}
    if memory:
        wrapped = jax.jit(lambda p, v, s: sysid.simulate(p, v, dt=DT, x0=s, method=method))
        stats = wrapped.lower(params, u, x0).compile().memory_analysis()
        record["xla_peak_mb"] = getattr(stats, "peak_memory_in_bytes", float("nan")) / 2**20
    record["rss_peak_mb_so_far"] = peak_rss_mb()
    return record, x_traj0


REDUCTIONS = {
    "all": ("theta", "alpha", "tip"),
    "tip": ("tip",),
}
"""Output sets of the reduced cases: the statistics are the peak |tip|, the RMS of the
last output named and the final hub angle where θ is among them."""


def _statistics(y):
    """Per-trajectory statistics of outputs y (..., N, p) ordered as in REDUCTIONS."""
    import jax.numpy as jnp

    return jnp.max(jnp.abs(y[..., -1]), -1), jnp.sqrt(jnp.mean(y[..., 0] ** 2, -1))


def run_reduced(method: str, batch: int, n: int, outputs: str) -> dict:
    """``sysid.simulate_reduce`` against ``simulate`` followed by the same reduction."""
    import jax
    import jax.numpy as jnp

    import sysid

    names = REDUCTIONS[outputs]
    u_np, scale = make_batch(batch, n)
    params = batched_params(SETS[method], scale)
    u = jnp.asarray(u_np)
    x0 = jnp.asarray(X0)
    plant = sysid.get_plant(None)
    rows = [plant.output_names.index(name) for name in names]

    @jax.jit
    def from_states(x):
        c = plant.output_matrix(params)[..., rows, :]
        return _statistics(jnp.einsum("...on,...kn->...ko", c, x))

    def states_then_reduce():
        return jax.block_until_ready(
            from_states(sysid.simulate(params, u, dt=DT, x0=x0, method=method).x))

    def reduced():
        return jax.block_until_ready(sysid.simulate_reduce(
            params, u, _statistics, dt=DT, x0=x0, method=method, outputs=names))

    ours = best_time(reduced)
    full = best_time(states_then_reduce)
    difference = max(float(jnp.max(jnp.abs(a - b)))
                     for a, b in zip(reduced(), states_then_reduce(), strict=True))
    return {"method": method, "batch": batch, "n": n, "outputs": list(names), **ours,
            "states_then_reduce_s": full["best_s"],
            "times_faster_than_states": full["best_s"] / ours["best_s"],
            "max_abs_diff_vs_states": difference, "rss_peak_mb_so_far": peak_rss_mb()}


# --- python-control reference ---------------------------------------------------------------


class ControlReference:
    """python-control ss + c2d(zoh) + forced_response, one call per trajectory.

    Built once (trajectory 0's states kept for the comparison); :meth:`time` re-times it, so
    each of our cases gets a reference measured next to it on the same (noisy) machine.
    """

    def __init__(self, n: int, trajectories: int):
        import control

        import sysid

        self.n, self.trajectories = n, trajectories
        self.u, scale = make_batch(trajectories, n)
        lin = sysid.linear_model(batched_params(SETS["zoh"], scale))
        self.a, self.b = np.asarray(lin.A), np.asarray(lin.B)
        self.t = np.arange(n) * DT
        self.discrete = [self._c2d(i) for i in range(trajectories)]
        self.states0 = np.asarray(self._one(0)).T
        self.info = {"tool": f"python-control {control.__version__}: ss + c2d(zoh) + "
                             "forced_response of the discrete system (scipy dlsim)",
                     "n": n, "trajectories_timed": trajectories,
                     "per_traj_is_extrapolated": False, "timings": []}

    def _c2d(self, i: int):
        import control

        return control.c2d(control.ss(self.a[i], self.b[i], np.eye(4), np.zeros((4, 1))), DT,
                           "zoh")

    def _forced(self, sysd, i: int) -> np.ndarray:
        import control

        return control.forced_response(sysd, self.t, self.u[i], X0=np.asarray(X0)).states

    def _one(self, i: int) -> np.ndarray:
        return self._forced(self._c2d(i), i)

    def time(self) -> dict:
        """Best per-trajectory seconds: full (ss + c2d + forced_response) and forced alone."""

        def full():
            for i in range(self.trajectories):
                self._one(i)

        def forced():
            for i in range(self.trajectories):
                self._forced(self.discrete[i], i)

        timing = {"per_traj_s": best_time(full, budget_s=0.5)["best_s"] / self.trajectories,
                  "per_traj_forced_response_only_s":
                      best_time(forced, budget_s=0.5)["best_s"] / self.trajectories}
        self.info["timings"].append(timing)
        return timing


# --- scipy solve_ivp reference --------------------------------------------------------------


def numpy_vector_field(values: dict[str, float], coulomb_smoothing: float) -> Callable:
    """f(t, x, u) of MODEL.md §2 in plain Python floats (fastest for solve_ivp's 1-D calls)."""
    p = values
    b_v = p["eta_g"] * p["eta_m"] * p["Kt"] * p["Kg"] / p["Rm"]
    b_emf = b_v * p["Km"] * p["Kg"]
    jh, jl, ks, beq, bl, tc = p["Jh"], p["Jl"], p["Ks"], p["Beq"], p["Bl"], p["Tc"]
    mgh = p["m"] * p["g"] * p["h"]

    def f(t, x, u):
        theta, alpha, theta_dot, alpha_dot = x
        torque = b_v * u - b_emf * theta_dot
        coulomb = tc * math.tanh(theta_dot / coulomb_smoothing) if tc else 0.0
        hub = (ks * alpha + bl * alpha_dot - beq * theta_dot - coulomb + torque) / jh
        tip = (-ks * alpha - bl * alpha_dot - mgh * math.sin(theta + alpha)) / jl
        return [theta_dot, alpha_dot, hub, tip - hub]

    return f


def solve_restarted(f: Callable, u: np.ndarray, x0, *, method: str, rtol: float, atol: float,
                    max_step: float = math.inf) -> np.ndarray:
    """States (len(u), 4) at t_k, solve_ivp restarted on each [t_k, t_{k+1}) with u_k held."""
    from scipy.integrate import solve_ivp

    out = np.empty((len(u), 4))
    x = np.asarray(x0, float)
    out[0] = x
    for k in range(len(u) - 1):
        sol = solve_ivp(f, (0.0, DT), x, method=method, rtol=rtol, atol=atol,
                        max_step=max_step, args=(float(u[k]),))
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at sample {k}: {sol.message}")
        x = sol.y[:, -1]
        out[k + 1] = x
    return out


def check_vector_field(f: Callable, values: dict[str, float]) -> float:
    """Max abs difference between the plain-Python field and ``sysid.vector_field``."""
    import jax.numpy as jnp

    import sysid

    rng = np.random.default_rng(1)
    params = sysid.Params(**values)
    worst = 0.0
    for _ in range(20):
        x, u = rng.normal(size=4), float(rng.normal())
        ours = np.asarray(sysid.vector_field(params, jnp.asarray(x), u))
        worst = max(worst, float(np.max(np.abs(ours - np.asarray(f(0.0, x, u))))))
    return worst


class IvpReference:
    """scipy solve_ivp restarted per sample on trajectory 0 (nominal parameters).

    Builds the tight reference (DOP853 rtol 1e-12, atol 1e-14) over ``n`` samples, cross-checks
    it with max_step = dt/10, and records the error of the rtol 1e-8 runs against it;
    :meth:`time` re-times RK45 and DOP853 (rtol 1e-8) on ``samples`` samples and extrapolates
    the per-step time to ``n`` steps.
    """

    def __init__(self, n: int, samples: int):
        import scipy

        import sysid

        values = sysid.NAMED_SETS[SETS["ode"]].to_dict()
        self.f = numpy_vector_field(values, sysid.COULOMB_SMOOTHING)
        self.u = make_batch(1, n)[0][0]
        self.n, self.samples = n, min(samples, n)
        start = time.perf_counter()
        self.states0 = solve_restarted(self.f, self.u, X0, method="DOP853", **REF_TOL)
        tight = {"method": "DOP853", **REF_TOL, "samples": n,
                 "wall_s": time.perf_counter() - start}
        check_samples = min(n, 1000)
        check = solve_restarted(self.f, self.u[:check_samples], X0, method="DOP853",
                                max_step=DT / 10, **REF_TOL)
        tight["cross_check_samples"] = check_samples
        tight["vs_max_step_dt_over_10_max_abs"] = float(
            np.max(np.abs(check - self.states0[:check_samples])))
        errors = {}
        for method in ("RK45", "DOP853"):
            short = solve_restarted(self.f, self.u[:self.samples], X0, method=method, **IVP_TOL)
            errors[method] = float(np.max(np.abs(short - self.states0[:self.samples])))
        self.info = {"tool": f"scipy {scipy.__version__} solve_ivp (rtol {IVP_TOL['rtol']:g}, "
                             f"atol {IVP_TOL['atol']:g}) restarted per sample",
                     "n": n, "samples_timed": self.samples, "per_traj_is_extrapolated": True,
                     "vector_field_vs_sysid_max_abs": check_vector_field(self.f, values),
                     "max_abs_error_vs_tight": errors, "tight_reference": tight, "timings": []}

    def time(self) -> dict:
        """Per-step seconds of RK45 and DOP853, and the faster one's time for n steps."""
        timing: dict = {}
        for method in ("RK45", "DOP853"):
            run = best_time(lambda m=method: solve_restarted(
                self.f, self.u[:self.samples], X0, method=m, **IVP_TOL),
                min_repeats=2, max_repeats=3, budget_s=0.0)
            timing[f"{method}_per_step_s"] = run["best_s"] / (self.samples - 1)
        best = min(("RK45", "DOP853"), key=lambda m: timing[f"{m}_per_step_s"])
        timing["method"] = best
        timing["per_traj_s"] = timing[f"{best}_per_step_s"] * (self.n - 1)
        self.info["timings"].append(timing)
        return timing


# --- gradients ------------------------------------------------------------------------------


def run_grad(method: str, batch: int, n: int) -> dict:
    """Forward loss vs jax.grad of the loss w.r.t. every parameter field, both jitted."""
    import jax
    import jax.numpy as jnp

    import sysid

    u_np, scale = make_batch(batch, n)
    params = batched_params(SETS[method], scale)
    u = jnp.asarray(u_np)
    t = np.arange(n) * DT
    target = np.zeros((batch, n, 2))
    target[..., 0] = 0.1 * np.sin(2 * np.pi * 0.5 * t)
    target = jnp.asarray(target)
    x0 = jnp.asarray(X0)

    def loss(p, v, tgt):
        x = sysid.simulate(p, v, dt=DT, x0=x0, method=method).x
        return jnp.sum((x[..., 0] - tgt[..., 0]) ** 2 + (x[..., 1] - tgt[..., 1]) ** 2)

    forward = jax.jit(loss)
    gradient = jax.jit(jax.grad(loss))
    fwd = best_time(lambda: jax.block_until_ready(forward(params, u, target)))
    grd = best_time(lambda: jax.block_until_ready(gradient(params, u, target)))
    g = gradient(params, u, target)
    finite = all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(g))
    return {"method": method, "batch": batch, "n": n,
            "forward_first_s": fwd["first_s"], "forward_s": fwd["best_s"],
            "grad_first_s": grd["first_s"], "grad_s": grd["best_s"],
            "ratio": grd["best_s"] / fwd["best_s"], "grad_finite": finite,
            "rss_peak_mb_so_far": peak_rss_mb()}


# --- report ---------------------------------------------------------------------------------


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def fmt(value, spec: str = ".3g") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return format(value, spec)


def report(results: dict) -> str:
    """The Markdown report."""
    m = results["machine"]
    lines = [
        f"# sysid.simulate benchmark ({'quick' if results['quick'] else 'full'})",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores ({m['cores_usable']} usable), "
        f"jax {m['jax']} ({m['jax_backend']}), diffrax {m['diffrax']}, float64 "
        f"{'on' if m['float64'] else 'OFF'}; numpy {m['numpy']}, scipy {m['scipy']}, "
        f"python-control {m['control']}; sysid at {m['sysid_commit']}, simulate defaults "
        + ", ".join(f"{k} {v:g}" for k, v in m["simulate_defaults"].items())
        + f". dt = {DT * 1e3:g} ms, x0 = {list(X0)}, PRBS ±{LEVEL} V "
        f"(hold {HOLD}), Ks ×U[{1 - KS_SPREAD:g}, {1 + KS_SPREAD:g}] per trajectory.",
        "",
        "| method | B | N | first call (s) | our time per call (s) | bare write of the "
        "states (s) | × that floor | our traj-steps/s "
        "| XLA peak (MB) | reference | reference per-trajectory time (s) "
        "| speedup per trajectory (ours vs reference) | traj 0 max abs Δx vs reference |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    refs = results["references"]
    for case in results["cases"]:
        ref_name = ("python-control" if case["method"] == "zoh" else
                    f"solve_ivp {case['reference_best_method']} (extrapolated per step)")
        ref_time = case["reference_best_per_traj_s"]
        if case.get("skipped"):
            lines.append(f"| {case['method']} | {case['batch']} | {case['n']} | — | skipped: "
                         f"{case['skipped']} | — | — | — | — | {ref_name} | {ref_time:.3g} "
                         "| — | — |")
            continue
        lines.append(
            f"| {case['method']} | {case['batch']} | {case['n']} | {case['first_s']:.3g} "
            f"| {case['best_s']:.3g} | {case['write_floor_s']:.3g} "
            f"| {case['times_write_floor']:.2f} | {case['traj_steps_per_s']:.3g} "
            f"| {fmt(case.get('xla_peak_mb'), '.1f')} | {ref_name} | {ref_time:.3g} "
            f"| {case['speedup']:.3g}× | {case['traj0_max_abs_diff']:.2g} |")
    ctl, ivp = refs["control"], refs["ivp"]
    tight = ivp["tight_reference"]

    def spread(timings: list[dict], key: str, scale: float = 1.0, spec: str = ".3g") -> str:
        values = [t[key] * scale for t in timings]
        return f"{min(values):{spec}}–{max(values):{spec}}"

    lines += [
        "",
        "References are re-timed after each of our cases; the reference column and the speedup "
        "use the best (minimum) over the run, like our times. Over the run they ranged: "
        "python-control ss + c2d + forced_response "
        f"{spread(ctl['timings'], 'per_traj_s')} s per trajectory (forced_response alone "
        f"{spread(ctl['timings'], 'per_traj_forced_response_only_s')} s), on "
        f"{ctl['trajectories_timed']} trajectories of {ctl['n']} steps; solve_ivp "
        f"(rtol {IVP_TOL['rtol']:g}, atol {IVP_TOL['atol']:g}) timed on {ivp['samples_timed']} "
        "samples and extrapolated per step to N: " + ", ".join(
            f"{m} {spread(ivp['timings'], f'{m}_per_step_s', 1e6, '.1f')} µs/step (max abs "
            f"error vs the tight reference {e:.2g})"
            for m, e in ivp["max_abs_error_vs_tight"].items()) + ".",
        f"Tight reference: DOP853 rtol {tight['rtol']:g} atol {tight['atol']:g} restarted each "
        f"sample, {tight['samples']} samples ({tight['wall_s']:.2g} s); vs the same with "
        f"max_step = dt/10 on {tight['cross_check_samples']} samples: "
        f"{tight['vs_max_step_dt_over_10_max_abs']:.2g}. Plain-Python field vs "
        f"sysid.vector_field: {ivp['vector_field_vs_sysid_max_abs']:.2g}.",
        "",
        "| gradient: method | B | N | forward loss (s) | grad (s) | grad / forward "
        "| grad first call (s) | target ≤ 5× |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for g in results["grads"]:
        if g.get("skipped"):
            lines.append(f"| {g['method']} | {g['batch']} | {g['n']} | skipped: {g['skipped']} "
                         "| — | — | — | — |")
            continue
        lines.append(f"| {g['method']} | {g['batch']} | {g['n']} | {g['forward_s']:.3g} "
                     f"| {g['grad_s']:.3g} | {g['ratio']:.2f} | {g['grad_first_s']:.3g} "
                     f"| {verdict(g['ratio'] <= TARGET_GRAD_RATIO)} |")
    lines += [
        "",
        "| reduced: method | B | outputs | `simulate_reduce` (s) | `simulate` + the same "
        "reduction (s) | × faster | per trajectory vs reference | max abs Δ |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results["reduced"]:
        lines.append(f"| {r['method']} | {r['batch']} | {', '.join(r['outputs'])} "
                     f"| {r['best_s']:.3g} | {r['states_then_reduce_s']:.3g} "
                     f"| {r['times_faster_than_states']:.2f} | {r['speedup']:.3g}× "
                     f"| {r['max_abs_diff_vs_states']:.2g} |")
    lines += ["", "| target | measured | verdict |", "|---|---|---|"]
    for t in results["targets"]:
        lines.append(f"| {t['target']} | {t['measured']} | {t['verdict']} |")
    lines += ["", f"Peak RSS of the process: {results['rss_peak_mb']:.0f} MB; total wall "
              f"{results['wall_s']:.0f} s."]
    return "\n".join(lines)


def targets(results: dict) -> list[dict]:
    """The project's targets against the measured numbers (at B = 1024 or the largest B run)."""
    out = []
    for method, goal, ref in (("zoh", TARGET_ZOH_SPEEDUP, "python-control"),
                              ("ode", TARGET_ODE_SPEEDUP, "solve_ivp (rtol 1e-8)")):
        runs = [c for c in results["cases"] if c["method"] == method and not c.get("skipped")]
        at = [c for c in runs if c["batch"] == TARGET_BATCH] or runs[-1:]
        if not at:
            continue
        c = at[0]
        note = "" if c["batch"] == TARGET_BATCH else f" (B = {TARGET_BATCH} not run)"
        out.append({"target": f'"{method}" ≥ {goal:g}× {ref} per trajectory at B = '
                              f"{TARGET_BATCH}",
                    "measured": f"{c['speedup']:.3g}× at B = {c['batch']}{note}",
                    "verdict": verdict(c["speedup"] >= goal and not note)})
    for c in results["cases"]:
        if c["method"] == "zoh" and c["batch"] in (1024, 16384) and not c.get("skipped"):
            out.append({"target": f'"zoh" full states within 1.5× the bare write of them at '
                                  f"B = {c['batch']}",
                        "measured": f"{c['times_write_floor']:.2f}× ({c['best_s']:.3g} s "
                                    f"against {c['write_floor_s']:.3g} s)",
                        "verdict": verdict(c["times_write_floor"] <= 1.5)})
    for r in results["reduced"]:
        if r["method"] == "zoh" and r["batch"] == TARGET_BATCH:
            out.append({"target": f'reduced "zoh" ≥ {TARGET_REDUCED_SPEEDUP:g}× python-control '
                                  f"per trajectory at B = {TARGET_BATCH}",
                        "measured": f"{r['speedup']:.3g}× (outputs {', '.join(r['outputs'])})",
                        "verdict": verdict(r["speedup"] >= TARGET_REDUCED_SPEEDUP)})
    err = results["accuracy"]["ode_max_abs_state_error"]
    out.append({"target": f'"ode" max abs state error ≤ {TARGET_ODE_ERROR:g}',
                "measured": f"{err:.2g} (B = 1, {results['accuracy']['samples']} samples)",
                "verdict": verdict(err <= TARGET_ODE_ERROR)})
    grads = [g for g in results["grads"] if not g.get("skipped")]
    if grads:
        worst = max(grads, key=lambda g: g["ratio"])
        out.append({"target": f"gradient ≤ {TARGET_GRAD_RATIO:g}× forward (all cases)",
                    "measured": f"worst {worst['ratio']:.2f}× ({worst['method']}, "
                                f"B = {worst['batch']})",
                    "verdict": verdict(worst["ratio"] <= TARGET_GRAD_RATIO)})
    return out


# --- main -----------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="B in {1, 64} and 1000 steps (well under a minute)")
    parser.add_argument("--json", metavar="FILE", help="write every number to FILE")
    parser.add_argument("--max-call-s", type=float, default=60.0,
                        help="skip a case whose estimated single call exceeds this (s)")
    parser.add_argument("--ivp-samples", type=int, default=500,
                        help="samples solve_ivp (rtol 1e-8) is timed on")
    parser.add_argument("--control-trajectories", type=int, default=5,
                        help="trajectories python-control is timed on")
    parser.add_argument("--no-memory", action="store_true",
                        help="skip XLA memory analysis (saves one compile per case)")
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)

    wall = time.perf_counter()
    if args.quick:
        TIMING["budget_s"] = 0.5
    batches = (1, 64) if args.quick else (1, 64, 1024, 16384)
    n = 1000 if args.quick else 5000
    grad_batches = {"zoh": (1, 64) if args.quick else (1, 64, 1024), "ode": (1, 64)}
    results: dict = {"quick": args.quick, "machine": machine_info(), "dt": DT, "x0": list(X0),
                     "n": n, "cases": [], "grads": []}

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - wall:7.1f} s] {msg}", file=sys.stderr, flush=True)

    log("references")
    references = {"zoh": ControlReference(n, args.control_trajectories),
                  "ode": IvpReference(n, args.ivp_samples)}
    results["references"] = {"control": references["zoh"].info, "ivp": references["ode"].info}

    for method in ("zoh", "ode"):
        ref = references[method]
        previous = None
        for batch in batches:
            estimate = (None if previous is None else
                        previous["best_s"] * batch / previous["batch"])
            need = 3 * batch * n * 5 * 8
            if estimate is not None and estimate > args.max_call_s:
                reason = (f"estimated {estimate:.0f} s per call (> {args.max_call_s:g} s) from "
                          f"B = {previous['batch']}")
            elif need > mem_available_bytes():
                reason = f"needs ~{need / 2**30:.1f} GiB, more than available"
            else:
                reason = None
            if reason:
                log(f"{method} B={batch}: skipped ({reason})")
                results["cases"].append({"method": method, "set": SETS[method], "batch": batch,
                                         "n": n, "skipped": reason,
                                         "estimated_call_s": estimate})
                continue
            log(f"{method} B={batch}")
            case, x_traj0 = run_ours(method, batch, n, memory=not args.no_memory)
            case["reference"] = ref.time()
            case["speedup_vs_adjacent_reference"] = (case["reference"]["per_traj_s"]
                                                     / (case["best_s"] / batch))
            case["traj0_max_abs_diff"] = float(np.max(np.abs(x_traj0 - ref.states0)))
            results["cases"].append(case)
            previous = case
            if method == "ode" and batch == 1:
                results["accuracy"] = {
                    "ode_max_abs_state_error": case["traj0_max_abs_diff"],
                    "ode_max_abs_error_per_state":
                        np.max(np.abs(x_traj0 - ref.states0), axis=0).tolist(),
                    "samples": n, "reference": ref.info["tight_reference"]}

    results["reduced"] = []
    reduced_batches = {"zoh": (64,) if args.quick else (1024, 16384),
                       "ode": (64,) if args.quick else (1024,)}
    for method in ("zoh", "ode"):
        for batch in reduced_batches[method]:
            for outputs in REDUCTIONS:
                log(f"reduced {method} B={batch} outputs={outputs}")
                results["reduced"].append(run_reduced(method, batch, n, outputs))
                results["reduced"][-1]["reference"] = references[method].time()

    for method, key in (("zoh", "control"), ("ode", "ivp")):
        info = results["references"][key]
        best = min(info["timings"], key=lambda t: t["per_traj_s"])
        info["best"] = best
        for case in results["cases"]:
            if case["method"] == method:
                case["reference_best_per_traj_s"] = best["per_traj_s"]
                case["reference_best_method"] = best.get("method", "")
                if not case.get("skipped"):
                    case["speedup"] = best["per_traj_s"] / (case["best_s"] / case["batch"])
        for case in results["reduced"]:
            if case["method"] == method:
                case["speedup"] = best["per_traj_s"] / (case["best_s"] / case["batch"])

    for method in ("zoh", "ode"):
        forward = {c["batch"]: c for c in results["cases"]
                   if c["method"] == method and not c.get("skipped")}
        for batch in grad_batches[method]:
            estimate = 10 * forward[batch]["best_s"] if batch in forward else math.inf
            if estimate > args.max_call_s:
                log(f"grad {method} B={batch}: skipped")
                results["grads"].append({"method": method, "batch": batch, "n": n,
                                         "skipped": f"estimated > {args.max_call_s:g} s"})
                continue
            log(f"grad {method} B={batch}")
            results["grads"].append(run_grad(method, batch, n))

    results["rss_peak_mb"] = peak_rss_mb()
    results["wall_s"] = time.perf_counter() - wall
    results["targets"] = targets(results)
    print(report(results))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
