"""Random starts of a two-mode link fit, with and without the mode search.

An 8 s PRBS log of ``flexlink:2`` (quanser2010 with a second bending mode at 6.3× the first
hub-held frequency, gauge gain 0.8, bias 30 mV) simulated by the nonlinear solver, θ on a
4096-count encoder, α with N(0, 2e-4²) rad gauge noise. Each start scales Ks, Jl, Ks2, Jl2,
c2, gs, Km, Kt by independent log-uniform factors in ×0.6 … ×1.6 and sets u0 = 0; a start
"reaches the truth" when every one of them ends within 1 % and u0 within 1 mV.

    .venv/bin/python experiments/flexlink_starts.py [--starts 8] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sysid  # noqa: E402
from sysid import signals  # noqa: E402

BASE = sysid.NAMED_SETS["quanser2010"]
F1 = float(np.sqrt(BASE.Ks / BASE.Jl) / (2 * np.pi))
JL2 = 2.0e-4
TRUTH = BASE.replace(Jl2=JL2, Ks2=JL2 * (2 * np.pi * 6.3 * F1) ** 2, Bl2=2e-5, c2=0.6, gs=0.8,
                     u0=0.03)
FREE = ("Ks", "Jl", "Ks2", "Jl2", "c2", "gs", "Km", "Kt", "u0")


def log(seed: int = 4) -> sysid.Experiment:
    dt, n = 0.002, 4000
    u = signals.from_spec("prbs:1.5", n, dt)
    traj = sysid.simulate(TRUTH, u, dt=dt, method="ode", plant="flexlink:2")
    count = 2 * np.pi / 4096
    theta = np.round(np.asarray(traj.theta) / count) * count
    alpha = np.asarray(traj.alpha) + np.random.default_rng(seed).normal(0.0, 2e-4, n)
    return sysid.Experiment(t=dt * np.arange(n), u=u, theta=theta, alpha=alpha, dt=dt)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    record = log()
    rng = np.random.default_rng(args.seed)
    tally = {"search": 0, "plain": 0}
    seconds = {"search": [], "plain": []}
    for k in range(args.starts):
        factors = {name: float(np.exp(rng.uniform(np.log(0.6), np.log(1.6))))
                   for name in FREE if name != "u0"}
        start = TRUTH.replace(**{n: getattr(TRUTH, n) * f for n, f in factors.items()}, u0=0.0)
        line = [f"start {k}: f1 x{np.sqrt(factors['Ks'] / factors['Jl']):.2f}, "
                f"f2 x{np.sqrt(factors['Ks2'] / factors['Jl2']):.2f}"]
        for label, search in (("search", sysid.identify.MODE_SEARCH_SCALES), ("plain", None)):
            began = time.perf_counter()
            result = sysid.fit(record, start, free=FREE, plant="flexlink:2", mode_search=search)
            seconds[label].append(time.perf_counter() - began)
            worst = max(abs(float(getattr(result.params, n)) / float(getattr(TRUTH, n)) - 1)
                        for n in FREE if n != "u0")
            bias = abs(float(result.params.u0) - 0.03)
            ok = worst < 0.01 and bias < 1e-3
            tally[label] += ok
            line.append(f"{label}: worst {100 * worst:.3g} %, u0 off {1e3 * bias:.3g} mV, "
                        f"{seconds[label][-1]:.1f} s {'ok' if ok else 'MISSED'}")
        print("; ".join(line), flush=True)
    for label in tally:
        print(f"{label}: {tally[label]}/{args.starts} reached the truth, median "
              f"{np.median(seconds[label]):.1f} s per fit")


if __name__ == "__main__":
    main()
