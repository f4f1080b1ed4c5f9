"""Classical designs on the linear model: the default LQR weights (:func:`lqr_weights`),
continuous and sampled LQR (:func:`lqr`), pole placement (:func:`place`), the loop's
least-damped mode (:func:`loop_mode`), and the parameter grid a robust design is checked
on (:func:`grid_samples`)."""

from __future__ import annotations

import numpy as np
from jax.typing import ArrayLike

from ..errors import ArgumentError, ParamsError, WorkLimitError
from ..limits import MAX_GRID_PLANTS
from ..model import least_damped_pair, linear_model
from ..params import PARAM_NAMES, Params
from ..plants import FlexLink, Plant, get_plant
from ..zoh import discretize
from ._loop import _is_real


def lqr_weights(plant: str | Plant | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The default LQR weights (Q (n, n), R (1, 1)) of ``plant`` (cost ∫ xᵀQx + uᵀRu dt,
    x in rad and rad/s, u in V), both diagonal:

    - ``flexjoint``: the Quanser setup's Q = diag(170, 50, 0.2, 2), R = 1 (MODEL.md §6);
    - ``flexlink:N``: the same per kind of state: 170 on θ, 50 on each deflection α_i,
      0.2 on θ̇, 2 on each α̇_i; R = 1;
    - any other plant: 170 on ``hub_position``, 0.2 on ``hub_rate``, 1 on every other
      state; R = 1 (a starting point: weigh its states to taste with ``lqr(q=…)``).
    """
    plant = get_plant(plant)
    size = plant.n_states
    if isinstance(plant, FlexLink):
        modes = plant.modes
        diagonal = [170.0] + [50.0] * modes + [0.2] + [2.0] * modes
    else:
        diagonal = [1.0] * size
        diagonal[plant.hub_position] = 170.0
        diagonal[plant.hub_rate] = 0.2
    return np.diag(np.asarray(diagonal, float)), np.eye(1)


def lqr(params: Params, q: ArrayLike | None = None, r: ArrayLike | None = None, *,
        dt: float | None = None, plant: str | Plant | None = None) -> np.ndarray:
    """LQR gain K (n,) for u = −K x of ``plant`` (default ``flexjoint``): continuous (``dt``
    None; cost ∫ xᵀQx + uᵀRu dt), or MATLAB ``dlqr``'s on the ZOH-sampled plant (``dt`` in
    s; cost Σ xᵀQx + uᵀRu per sample).

    ``q`` (n, n) and ``r`` (1, 1) default to :func:`lqr_weights` of the plant (the Quanser
    weights for the flexible joint); unbatched parameters. The design ignores the input
    delay and bias.
    """
    plant = get_plant(plant)
    plant.check_params(params)
    q0, r0 = lqr_weights(plant)
    q = q0 if q is None else np.asarray(q, float)
    r = r0 if r is None else np.atleast_2d(np.asarray(r, float))
    size = plant.n_states
    if q.shape != (size, size):
        raise ArgumentError(f"q must be ({size}, {size}) for plant {plant.spec}, got shape "
                            f"{q.shape}", argument="q")
    import scipy.linalg

    lin = linear_model(params, plant=plant)
    a, b = np.asarray(lin.A, float), np.asarray(lin.B, float)
    if dt is None:
        p = scipy.linalg.solve_continuous_are(a, b, q, r)
        return np.linalg.solve(r, b.T @ p)[0]
    ad, bd = (np.asarray(v, float) for v in discretize(params, dt, plant=plant))
    bd = bd[:, None]
    p = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    return np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)[0]


def place(params: Params, poles: ArrayLike, *, dt: float | None = None,
          plant: str | Plant | None = None) -> np.ndarray:
    """Pole-placement gain K (n,) for u = −K x of ``plant`` (default ``flexjoint``; n
    ``poles`` [1/s]); with ``dt`` [s], the s-plane ``poles`` are mapped by e^{s dt} and
    placed on the ZOH-sampled plant (MODEL.md §6's discrete design)."""
    plant = get_plant(plant)
    plant.check_params(params)
    poles = np.asarray(poles, complex)
    if poles.shape != (plant.n_states,):
        raise ArgumentError(f"poles must be {plant.n_states} for plant {plant.spec}, got shape "
                            f"{poles.shape}", argument="poles")
    if dt is None:
        lin = linear_model(params, plant=plant)
        a, b = np.asarray(lin.A, float), np.asarray(lin.B, float)
    else:
        ad, bd = discretize(params, dt, plant=plant)
        a, b = np.asarray(ad, float), np.asarray(bd, float)[:, None]
        poles = np.exp(poles * dt)
    import scipy.signal
    return scipy.signal.place_poles(a, b, poles).gain_matrix[0]


def loop_mode(params: Params, gains: ArrayLike, *, plant: str | Plant | None = None
              ) -> tuple[float, float]:
    """(ωn [rad/s], ζ) of the least-damped complex pole pair of the continuous loop A − B K
    of ``plant`` (``gains`` (n,); the mode a reference shaper for this loop should cancel;
    the input delay is not part of it); unbatched. ValueError if the loop has no
    oscillatory pair."""
    plant = get_plant(plant)
    lin = linear_model(params, plant=plant)
    gains = _gain_vector(gains, plant, "gains")
    poles = np.linalg.eigvals(np.asarray(lin.A, float) - np.asarray(lin.B, float) @ gains[None])
    _, omega, zeta = least_damped_pair(poles)
    if not np.isfinite(zeta):
        raise ArgumentError("the closed loop has no oscillatory pole pair to shape",
                            argument="gains")
    return float(omega), float(zeta)


def _gain_vector(gains: ArrayLike, plant: Plant, name: str) -> np.ndarray:
    """``gains`` as a float vector (n,) for ``plant``, or :class:`~sysid.ArgumentError`."""
    gains = np.asarray(gains, dtype=float)
    if gains.shape != (plant.n_states,):
        raise ArgumentError(f"{name} must be {plant.n_states} gains for plant {plant.spec} "
                            f"(states {', '.join(plant.state_names)}), got shape {gains.shape}",
                            argument=name)
    return gains


def grid_samples(params: Params, spreads: dict[str, float], *, levels: int = 3,
                 max_plants: int = MAX_GRID_PLANTS) -> Params:
    """A batched :class:`~sysid.params.Params` on the grid of each named parameter scaled by
    ``levels`` factors evenly spaced in [1 − s, 1 + s] (s = ``spreads[name]``, a fraction in
    (0, 1)): with the defaults the 3ⁿ grid {0.8, 1, 1.2}ⁿ for spreads of 0.2. The nominal
    point is included when ``levels`` is odd.

    Refused before anything is built: a grid of more than ``max_plants`` plants
    (``levels`` ** len(spreads); :class:`~sysid.WorkLimitError`, argument ``"spreads"``),
    and a grid value that breaks a physical law, such as an efficiency above 1
    (:class:`~sysid.ParamsError` naming the parameter, the nominal value and the spread).
    """
    if not spreads:
        raise ArgumentError("spreads must name at least one parameter", argument="spreads")
    if isinstance(levels, bool) or not isinstance(levels, int | np.integer) or levels < 2:
        raise ArgumentError(f"levels must be an integer >= 2, got {levels!r}", argument="levels")
    for name, spread in spreads.items():
        if name not in PARAM_NAMES:
            raise ArgumentError(f"unknown parameter {name!r} in spreads (known: "
                                f"{', '.join(PARAM_NAMES)})", argument="spreads")
        if not (_is_real(spread) and 0 < spread < 1):
            raise ArgumentError(f"spread of {name} must be a fraction in (0, 1), got {spread!r}",
                                argument="spreads")
    plants = float(levels) ** len(spreads)
    if not plants <= max_plants:
        raise WorkLimitError(f"spreads: a grid of {levels} levels of {len(spreads)} parameters "
                             f"({', '.join(spreads)}) has {plants:.4g} plants, past the ceiling "
                             f"of {max_plants:.4g} (spread fewer parameters, or raise the "
                             "ceiling with max_plants=)", argument="spreads", requested=plants,
                             limit=float(max_plants))
    axes = []
    for name, spread in spreads.items():
        nominal = np.asarray(getattr(params, name), dtype=float)
        if nominal.shape != ():
            raise ArgumentError(f"grid_samples needs an unbatched params; {name!r} has shape "
                                f"{nominal.shape}", argument="params")
        axis = float(nominal) * np.linspace(1 - spread, 1 + spread, int(levels))
        try:
            params.replace(**{name: axis})
        except ParamsError as err:
            raise ParamsError(f"spreads: {name} = {float(nominal):g} with spread {spread:g} "
                              f"gives {axis.min():g} .. {axis.max():g} on the grid, and "
                              f"{str(err).removeprefix('Params: ')}", argument="spreads") from None
        axes.append(axis)
    mesh = [m.ravel() for m in np.meshgrid(*axes, indexing="ij")]
    return params.replace(**dict(zip(spreads, mesh, strict=True)))
