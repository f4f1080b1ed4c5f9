"""Does a friction law that truly sticks lift held-out θ on the real SRV02 log?

The package's nonlinear model smooths the hub's Coulomb friction as Tc·tanh(θ̇/ε), which
can never hold the hub exactly still. This trial replaces it, for the structure that
``sysid select`` chooses (``flexlink:2``, delay 1, bias and gauge gain), by an implicit
stick–slip step (Moreau time-stepping): each sample is cut into ``--substeps`` exact-ZOH
steps of the linear model, after each of which the friction impulse that would stop the
hub is applied if it is within ±T·h (the hub then sticks exactly), else ±T·h opposing the
motion. T is the kinetic Tc while the hub moves and, with ``--static``, a separate
break-away Ts while it is stuck.

For each split (fit on one half, validate on the other, as ``real_flexlink.py``) the
tool's tanh fit is the start; the stick–slip model's parameters and initial state are
refitted by scipy's LM on the exact JAX Jacobian; both are scored open loop on the held-out
half from an initial state estimated there and from rest. Measured on the 2-core VM on
2026-12-15 (4 substeps): held-out θ / α 95.21 / 92.23 % (Coulomb) and 95.28 / 92.27 %
(with Ts, which fits to ≈ 0) against the tanh law's 95.40 / 92.30 % on the first split,
93.20 / 90.74 % and 93.30 / 90.76 % against 93.51 / 90.74 % on the second. It does not
lift θ, so the package keeps the tanh law (issue 13: keep it only if it does).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

sys.path.insert(0, str(Path(__file__).parent))
import real_flexlink  # noqa: E402

import sysid  # noqa: E402
from sysid.simulate import effective_input  # noqa: E402
from sysid.zoh import zoh_matrices  # noqa: E402

PLANT = sysid.get_plant("flexlink:2")
FREE = ("Ks", "Jl", "Km", "Kt", "Tc", "u0", "gs", "Ks2", "Jl2", "c2")
SIGNED = {"u0", "c2"}  # fitted on a linear scale; the rest in logs
ROWS = np.array([PLANT.output_names.index(name) for name in PLANT.measured])


def simulate_stick_slip(params: sysid.Params, u, x0, dt: float, *, substeps: int,
                        breakaway=None):
    """States (N, n) of the linear link model with the hub's friction as an implicit
    stick–slip impulse after each of ``substeps`` ZOH steps per sample; ``breakaway`` [N m]
    is the static friction while stuck (None: Tc)."""
    n = PLANT.n_states
    rate = PLANT.hub_rate
    lin = PLANT.linear_model(params, gravity=True)
    h = dt / substeps
    ad, bd = zoh_matrices(lin.A, lin.B, h)
    bd = bd[..., 0]
    # the state change per unit hub-torque impulse [N m s]: θ̇ += 1/Jh, each α̇ᵢ −= 1/Jh
    kick = jnp.zeros(n).at[n // 2:].set(-1.0 / params.Jh).at[rate].set(1.0 / params.Jh)

    def sample(x, u_k):
        for _ in range(substeps):
            stuck = x[rate] == 0  # exactly zero only after a stick
            x = ad @ x + bd * u_k
            stopping = params.Jh * x[rate]  # the impulse that would stop the hub
            limit = (params.Tc if breakaway is None
                     else jnp.where(stuck, breakaway, params.Tc)) * h
            x = x - jnp.clip(stopping, -limit, limit) * kick
            x = x.at[rate].set(jnp.where(jnp.abs(stopping) <= limit, 0.0, x[rate]))
        return x, x

    _, states = jax.lax.scan(sample, x0, effective_input(params, u))
    return jnp.concatenate([x0[None], states[:-1]])


def _measured(record) -> np.ndarray:
    return np.stack([np.asarray(record.theta), np.asarray(record.alpha)])


def _fit_percent(y, y_model) -> list[float]:
    return [float(100 * (1 - np.linalg.norm(y[i] - y_model[i])
                         / np.linalg.norm(y[i] - y[i].mean()))) for i in range(len(y))]


def _problem(record, names, *, substeps, static):
    """Jitted normalised residuals and Jacobian in z = (coordinates of ``names``[, log Ts],
    x0), and the unpacking of z into (params, breakaway)."""
    y = jnp.asarray(_measured(record))
    u, dt = jnp.asarray(record.u, float), float(record.dt)
    scale = jnp.asarray(np.std(_measured(record), axis=1))[:, None]
    count = len(names) + (1 if static else 0)

    def unpack(z, base):
        values = {name: z[i] if name in SIGNED else jnp.exp(z[i])
                  for i, name in enumerate(names)}
        return base.replace(**values), (jnp.exp(z[len(names)]) if static else None)

    def residuals(z, base):
        params, breakaway = unpack(z, base)
        x = simulate_stick_slip(params, u, z[count:], dt, substeps=substeps,
                                breakaway=breakaway)
        y_model = x @ PLANT.output_matrix(params)[ROWS].T
        return ((y_model.T - y) / scale).ravel()

    return jax.jit(residuals), jax.jit(jax.jacfwd(residuals)), unpack, count


def _least_squares(residuals, jacobian, z0, base):
    return scipy.optimize.least_squares(lambda z: np.asarray(residuals(z, base)), z0,
                                        jac=lambda z: np.asarray(jacobian(z, base)),
                                        method="lm", max_nfev=200).x


def trial(fitted_on, held_out, start, *, substeps: int, static: bool) -> dict:
    tool = sysid.fit(fitted_on, start, free=FREE, method="ode", plant=PLANT)
    tool_held = sysid.compare(held_out, tool.params, method="ode", plant=PLANT)
    tool_rest = sysid.compare(held_out, tool.params, method="ode", plant=PLANT,
                              estimate_x0=False)
    residuals, jacobian, unpack, count = _problem(fitted_on, FREE, substeps=substeps,
                                                  static=static)
    z0 = [np.log(float(getattr(tool.params, n))) if n not in SIGNED
          else float(getattr(tool.params, n)) for n in FREE]
    if static:
        z0.append(np.log(1.5 * float(tool.params.Tc)))
    z = _least_squares(residuals, jacobian, np.concatenate([z0, tool.x0[0]]), tool.params)
    params, breakaway = unpack(jnp.asarray(z[:count]), tool.params)
    params = params.replace(**{n: float(getattr(params, n)) for n in FREE})
    # held out: the initial state estimated there with the parameters fixed, and from rest
    residuals, jacobian, _, _ = _problem(held_out, (), substeps=substeps, static=False)
    x0 = _least_squares(residuals, jacobian, np.asarray(tool_held.x0[0]), params)
    y = _measured(held_out)
    rest = np.asarray(PLANT.state_guess(params, y[:, 0], np.zeros(len(y))))
    scores = {}
    for label, start_state in (("held_out", x0), ("from_rest", rest)):
        x = simulate_stick_slip(params, jnp.asarray(held_out.u, float), jnp.asarray(start_state),
                                float(held_out.dt), substeps=substeps, breakaway=breakaway)
        scores[label] = _fit_percent(y, np.asarray(x @ PLANT.output_matrix(params)[ROWS].T).T)
    return {"tanh": {"held_out": list(tool_held.fit_percent[0].values()),
                     "from_rest": list(tool_rest.fit_percent[0].values()),
                     "Tc": float(tool.params.Tc)},
            "stick_slip": {**scores, "Tc": float(params.Tc),
                           "Ts": None if breakaway is None else float(breakaway)}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=real_flexlink.DEFAULT_DATA)
    parser.add_argument("--substeps", type=int, default=4, help="friction steps per sample")
    parser.add_argument("--static", action="store_true", help="fit a break-away Ts too")
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        print(f"skipped: the real log folder {args.data} is not here")
        return 0
    jax.config.update("jax_enable_x64", True)
    first, second = real_flexlink.halves(sysid.load_quanser_flexlink(args.data))
    start = real_flexlink.starting_parameters().replace(delay=1)
    for label, (a, b) in {"first -> second": (first, second),
                          "second -> first": (second, first)}.items():
        result = trial(a, b, start, substeps=args.substeps, static=args.static)
        print(label, json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
