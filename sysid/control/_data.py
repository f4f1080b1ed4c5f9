"""Closed-loop logs as a lab records them: :func:`closed_loop_log` runs a full-state feedback
law on the sampled plant with a random hub torque disturbing it and noisy, quantised
encoders feeding the controller, so the logged voltage is correlated with the disturbance
(the case where output-error identification is biased)."""

from __future__ import annotations

import math

import numpy as np
from jax.typing import ArrayLike

from ..data import Experiment
from ..errors import ArgumentError
from ..params import Params
from ..plants import Plant, get_plant
from ..zoh import discretize
from ._loop import _filter_matrices, _is_real


def _torque_per_volt(params: Params) -> float:
    """Hub torque per volt at stall [N m/V]: ηg Kg ηm Kt / Rm (a hub torque τ acts on the
    linear model as τ / this many volts at the motor)."""
    return float(params.eta_g * params.Kg * params.eta_m * params.Kt / params.Rm)


def closed_loop_log(
    params: Params,
    gains: ArrayLike,
    reference: ArrayLike,
    *,
    dt: float = 0.002,
    vmax: float = 10.0,
    torque_noise: float = 0.0,
    noise: float = 0.0,
    quantize: int | None = None,
    dither: ArrayLike | None = None,
    filter_hz: float = 50.0,
    filter_zeta: float = 0.9,
    seed: int = 0,
    plant: str | Plant | None = None,
) -> Experiment:
    """The log of the loop u_k = clip(K (r_k e_hub − x̂_k) + dither_k, ±vmax) on the exact
    ZOH of the linear model of ``params`` (its delay and bias included).

    - ``gains`` K (n,) [V per state unit]; ``reference`` (N,) the hub angle r_k [rad].
    - ``torque_noise`` [N m]: a white hub torque τ_k ~ N(0, σ²), held over each sample and
      entering as τ_k / (ηg Kg ηm Kt / Rm) volts at the motor (not logged): the process
      noise.
    - The controller sees what the rig's encoders give: each measured channel plus N(0,
      ``noise``²) rad, rounded to ``quantize`` counts per revolution; x̂ is the plant's
      state guess from those angles and their 2nd-order dirty derivative (``filter_hz``,
      ``filter_zeta``, as :func:`closed_loop`'s ``velocity="filtered"``).
    - ``dither`` (N,) [V] is added to the command (an excitation; None for none).

    The log holds the command as sent (``u``, after the clip) and the measured angles, as a
    DAQ would. Draws from ``numpy.random.default_rng(seed)``: the N torques, then the
    channels' N noise samples each.
    """
    plant = get_plant(plant)
    plant.check_params(params)
    reference = np.asarray(reference, dtype=float)
    gains = np.asarray(gains, dtype=float)
    size = plant.n_states
    if reference.ndim != 1 or reference.size < 2:
        raise ArgumentError(f"reference must be a vector of at least 2 samples, got shape "
                            f"{reference.shape}", argument="reference")
    if gains.shape != (size,):
        raise ArgumentError(f"gains must have shape ({size},), got {gains.shape}",
                            argument="gains")
    for name, value in (("dt", dt), ("vmax", vmax)):
        if not (_is_real(value) and math.isfinite(value) and value > 0):
            raise ArgumentError(f"{name} must be a positive number, got {value!r}",
                                argument=name)
    for name, value in (("torque_noise", torque_noise), ("noise", noise)):
        if not (_is_real(value) and math.isfinite(value) and value >= 0):
            raise ArgumentError(f"{name} must be a number >= 0, got {value!r}", argument=name)
    n = reference.size
    extra = np.zeros(n) if dither is None else np.asarray(dither, dtype=float)
    if extra.shape != (n,):
        raise ArgumentError(f"dither must have shape ({n},) like the reference, got "
                            f"{extra.shape}", argument="dither")
    ad, bd = (np.asarray(m, dtype=float) for m in discretize(params, dt, plant=plant))
    c = np.asarray(plant.output_matrix(params), dtype=float)
    measure = c[[plant.output_names.index(name) for name in plant.measured]]  # (m, n)
    fa, fb = (np.asarray(m, dtype=float) for m in _filter_matrices(filter_hz, filter_zeta, dt))
    guess = _state_guess_map(plant, params, len(measure))
    rng = np.random.default_rng(seed)
    disturbance = rng.normal(0.0, torque_noise, n) / _torque_per_volt(params) \
        if torque_noise > 0 else np.zeros(n)
    channel_noise = rng.normal(0.0, noise, (len(measure), n)) if noise > 0 else \
        np.zeros((len(measure), n))
    count = None if quantize is None else 2.0 * np.pi / quantize
    delay, bias, hub = int(params.delay), float(params.u0), plant.hub_position
    x = np.zeros(size)
    z = None  # the dirty derivative's states (m, 2), started at the first reading
    line = np.zeros(delay)
    u_log, y_log = np.empty(n), np.empty((len(measure), n))
    target = np.zeros(size)
    for k in range(n):
        y = measure @ x + channel_noise[:, k]
        if count is not None:
            y = np.round(y / count) * count + 0.0
        if z is None:  # the filter starts at the first reading, at rest (as closed_loop)
            z = np.stack([y, np.zeros_like(y)], 1)
        estimate = guess(y, z[:, 1])
        z = z @ fa.T + fb[None, :] * y[:, None]
        target[hub] = reference[k]
        u = float(np.clip(gains @ (target - estimate) + extra[k], -vmax, vmax))
        u_log[k], y_log[:, k] = u, y
        if delay:
            applied, line = line[0], np.append(line[1:], u)
        else:
            applied = u
        x = ad @ x + bd * (applied + bias + disturbance[k])
    angles = {name: y_log[i] for i, name in enumerate(plant.measured)}
    return Experiment(t=dt * np.arange(n), u=u_log, dt=dt, theta=angles.get("theta"),
                      alpha=angles.get("alpha"),
                      metadata={"source": "sysid.control.closed_loop_log", "format":
                                "synthetic closed loop",
                                "settings": {"torque_noise": torque_noise, "noise": noise,
                                             "quantize": quantize, "seed": seed,
                                             "gains": gains.tolist()}})


def _state_guess_map(plant: Plant, params: Params, channels: int):
    """``plant.state_guess`` for one sample as a numpy function of (y (m,), rate (m,)): an
    affine map read off once (each step would otherwise dispatch a dozen small JAX
    operations), or the plant's own call where its guess is not affine."""
    eye, none = np.eye(channels), np.zeros((channels, channels))
    offset = np.asarray(plant.state_guess(params, none[0], none[0]), dtype=float)
    from_y = np.asarray(plant.state_guess(params, eye, none), dtype=float) - offset
    from_rate = np.asarray(plant.state_guess(params, none, eye), dtype=float) - offset

    def affine(y, rate):
        return offset + y @ from_y + rate @ from_rate

    probe = np.random.default_rng(0).normal(size=(2, channels))
    exact = np.asarray(plant.state_guess(params, probe[0], probe[1]), dtype=float)
    if np.allclose(affine(probe[0], probe[1]), exact, rtol=1e-12, atol=1e-12):
        return affine
    return lambda y, rate: np.asarray(plant.state_guess(params, y, rate), dtype=float)
