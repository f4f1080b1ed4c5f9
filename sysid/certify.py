"""Certify a design on many plants: the distribution of its metrics over N drawn plants.

A design that met its targets on the nominal model (or on a 3ⁿ grid) meets them on how many
of the plants the data allow? :func:`draw_plants` draws N parameter sets — from a fit's
covariance (log-normal) or from ranges of named parameters — and :func:`certify` runs one
design on all of them: the sampled, saturated closed loop of a ``sysid tune`` result
(:class:`LoopDesign`), or the residual vibration of an input shaper on each plant's arm
mode. The :class:`Certificate` holds each plant's metrics, their worst case, quantiles, the
fraction meeting a specification and the worst plants.

The draws are cut into blocks of :data:`BLOCK` plants. Every block is evaluated by one
device, the blocks dealt out over the devices of this process (``shard_batch``) and, when
JAX's multi-controller runtime is up (``jax.distributed.initialize``), over the processes
and hosts; each process evaluates its blocks and the metrics are gathered into every
process. A block's numbers do not depend on which device or process computed it, so any
split gives the one-process answer exactly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from .errors import ArgumentError
from .limits import MAX_STATE_SAMPLES, check_work
from .params import PARAM_NAMES, PARAM_RANGES, Params
from .plants import Plant, get_plant

BLOCK = 512
"""Plants per device and call: the unit every process and device computes."""

QUANTILES = (0.05, 0.5, 0.95)
"""The quantiles a certificate reports of each metric."""


def draw_plants(params: Params, n: int, *, seed: int = 0,
                ranges: Mapping[str, tuple[float, float]] | None = None,
                free: Sequence[str] | None = None, covariance: Any = None) -> Params:
    """``n`` parameter sets about ``params``: a batched :class:`Params` (leaves (n,)).

    With ``ranges`` ({name: (low, high)}), each named parameter is drawn independently,
    log-uniform where both ends are positive, else uniform. With ``free`` and
    ``covariance`` (log units, as :class:`sysid.FitResult` reports them), log-normal
    about ``params`` (:func:`sysid.shaping.draw_params`). Seeded; one or the other."""
    if int(n) != n or n < 1:
        raise ArgumentError(f"n must be a whole number >= 1, got {n!r}", argument="n")
    n = int(n)
    if (ranges is None) == (covariance is None):
        raise ArgumentError("draw_plants needs ranges or a covariance (one of them)",
                            argument="ranges")
    if covariance is not None:
        from .shaping import draw_params

        return draw_params(params, tuple(free or ()), covariance, n, seed=seed)
    check_work(float(n) * max(len(ranges), 1), what=f"{n} draws of {len(ranges)} parameters",
               argument="n", unit="values")
    rng = np.random.default_rng(seed)
    changes = {}
    for name, bounds in ranges.items():
        if name not in PARAM_NAMES or name == "delay":
            raise ArgumentError(f"ranges: no parameter {name!r} to vary", argument="ranges")
        low, high = (float(v) for v in bounds)
        floor, ceiling = PARAM_RANGES.get(name, (-math.inf, math.inf))
        if not (math.isfinite(low) and math.isfinite(high) and low < high
                and floor <= low and high <= ceiling):
            raise ArgumentError(f"ranges: {name} needs finite low < high within its physical "
                                f"range {floor:g} … {ceiling:g}, got {low:g} … {high:g}",
                                argument="ranges")
        unit = rng.random(n)
        changes[name] = (low * (high / low) ** unit if low > 0 else low + (high - low) * unit)
    return params.replace(**changes)


class LoopDesign(NamedTuple):
    """A feedback design as ``sysid tune --json`` writes it: u = K (x_ref − x̂) for a
    ``step_deg`` hub step, sampled every ``dt`` [s], saturated at ``vmax`` [V], the
    reference shaped by ``shaper`` (a :class:`~sysid.shaping.Shaper` or None), the rates
    ``velocity`` ``"exact"`` or ``"filtered"``, the plant simulated by ``method``. A
    two-degree-of-freedom design adds ``feedforward`` u_ff (M,) [V] and ``state_reference``
    x_ref (M, n): u = u_ff + K (x_ref − x̂), both holding their last entry past sample M."""

    gains: tuple[float, ...]
    step_deg: float
    dt: float
    vmax: float
    shaper: Any = None
    velocity: str = "exact"
    method: str = "zoh"
    plant: str = "flexjoint"
    horizon: float = 1.5
    integral_zone: float = math.inf  # rad: where the integral (a last gain Ki) runs
    feedforward: Any = None
    state_reference: Any = None

    @classmethod
    def from_dict(cls, document: Mapping[str, Any], *, horizon: float | None = None
                  ) -> LoopDesign:
        """From a ``sysid tune`` JSON document (its ``K``, and ``Ki`` with
        ``integral_zone_deg`` if any, ``u_ff`` with ``x_ref`` if any, ``dt``, ``vmax``,
        ``shaper``, ``step_deg``, ``velocity``, ``method``, ``plant``, ``horizon``)."""
        from .shaping import Shaper

        pair = _pair_of(document)
        try:
            shaper = document.get("shaper")
            gains = [float(v) for v in document["K"]]
            zone = math.inf
            if document.get("Ki") is not None:  # integral action: the last gain
                gains.append(float(document["Ki"]))
                zone = math.radians(float(document.get("integral_zone_deg", math.inf)))
            return cls(gains=tuple(gains), integral_zone=zone,
                       step_deg=float(document["step_deg"]), dt=float(document["dt"]),
                       vmax=float(document["vmax"]),
                       shaper=None if shaper is None else Shaper.from_dict(shaper),
                       velocity=str(document.get("velocity", "exact")),
                       method=str(document.get("method", "zoh")),
                       plant=str(document.get("plant", "flexjoint")),
                       horizon=float(horizon if horizon is not None
                                     else document.get("horizon", 1.5)),
                       feedforward=pair[0], state_reference=pair[1])
        except KeyError as err:
            raise ArgumentError(f"a tune design needs {err.args[0]!r}",
                                argument="design") from None
        except (TypeError, ValueError) as err:
            raise ArgumentError(f"a tune design holds a value that is not a number: {err}",
                                argument="design") from None


def _pair_of(document: Mapping[str, Any]) -> tuple[Any, Any]:
    """(u_ff (M,), x_ref (M, n)) of a two-degree-of-freedom document, or (None, None)."""
    if ("u_ff" in document) != ("x_ref" in document):
        raise ArgumentError("a two-degree-of-freedom design needs both 'u_ff' and 'x_ref'",
                            argument="design")
    if "u_ff" not in document:
        return None, None
    try:
        u_ff = np.asarray(document["u_ff"], dtype=float)
        x_ref = np.asarray(document["x_ref"], dtype=float)
    except (TypeError, ValueError):
        raise ArgumentError("a tune design's 'u_ff' and 'x_ref' must be a list of numbers and "
                            "a list of equal-length rows of numbers", argument="design") from None
    if u_ff.ndim != 1 or u_ff.size == 0 or x_ref.ndim != 2 or x_ref.shape[0] != u_ff.size:
        raise ArgumentError(f"a tune design's 'x_ref' needs one row per 'u_ff' sample, got "
                            f"{u_ff.shape} and {x_ref.shape}", argument="design")
    if not (np.all(np.isfinite(u_ff)) and np.all(np.isfinite(x_ref))):
        raise ArgumentError("a tune design's 'u_ff' or 'x_ref' holds a value that is not "
                            "finite", argument="design")
    return u_ff, x_ref


LOOP_METRICS = ("tip_settling_s", "tip_overshoot_pct", "max_alpha_deg", "max_voltage")
SHAPER_METRICS = ("residual_vibration_pct",)


class Certificate(NamedTuple):
    """The metrics of one design over N plants (row i: plant i of the draws).

    ``metrics`` {name: (N,)} (a loop that never settles has tip_settling_s = +inf);
    ``limits`` {name: upper limit} the specification; ``meets`` (N,) whether each plant
    meets all of it; ``params`` {name: (N,)} the varied parameters' values; ``kind``
    ``"closed loop"`` or ``"shaper"``; ``devices`` and ``processes`` that computed it."""

    kind: str
    metrics: dict[str, np.ndarray]
    limits: dict[str, float]
    meets: np.ndarray
    params: dict[str, np.ndarray]
    devices: int
    processes: int

    @property
    def n(self) -> int:
        return int(self.meets.size)

    def fraction_meeting(self) -> float:
        return float(np.mean(self.meets))

    def worst(self, count: int = 10) -> list[dict[str, Any]]:
        """The ``count`` plants furthest past the specification (the largest ratio of a
        metric to its limit; without limits, the largest first metric: the settling time or
        the residual vibration), each with its index, parameters and metrics."""
        if self.limits:
            ratio = np.max(np.stack([self.metrics[name] / limit
                                     for name, limit in self.limits.items()]), axis=0)
        else:
            ratio = next(iter(self.metrics.values()))
        order = np.argsort(-np.where(np.isnan(ratio), np.inf, ratio), kind="stable")[:count]
        return [{"index": int(i),
                 "params": {k: float(v[i]) for k, v in self.params.items()},
                 "metrics": {k: _number(v[i]) for k, v in self.metrics.items()}}
                for i in order]

    def summary(self) -> dict[str, dict[str, Any]]:
        """Each metric's worst (largest), mean and :data:`QUANTILES`."""
        out = {}
        for name, values in self.metrics.items():
            finite = values[np.isfinite(values)]
            out[name] = {"worst": _number(np.max(values)) if values.size else None,
                         "mean": _number(np.mean(finite)) if finite.size else None,
                         "quantiles": {f"{q:g}": _number(np.quantile(values, q))
                                       for q in QUANTILES},
                         "limit": self.limits.get(name)}
        return out

    def to_dict(self, *, worst: int = 10) -> dict[str, Any]:
        return {"kind": self.kind, "plants": self.n, "devices": self.devices,
                "processes": self.processes, "fraction_meeting": self.fraction_meeting(),
                "limits": dict(self.limits), "metrics": self.summary(),
                "varied": sorted(self.params), "worst_plants": self.worst(worst)}


def _number(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _varied(samples: Params) -> dict[str, np.ndarray]:
    out = {}
    for name in PARAM_NAMES:
        leaf = getattr(samples, name, None)
        if leaf is not None and np.ndim(leaf) == 1:
            out[name] = np.asarray(leaf, dtype=float)
    return out


def _blocks_of_this_process(n: int) -> tuple[list[int], int, int]:
    """The block indices this process evaluates (dealt round-robin over processes), the
    number of blocks and the process count."""
    processes, index = jax.process_count(), jax.process_index()
    blocks = -(-n // BLOCK)
    return list(range(index, blocks, processes)), blocks, processes


def _evaluate(samples: Params, n: int, evaluate_group, names: tuple[str, ...]) -> np.ndarray:
    """(N, len(names)) metrics: this process's blocks in groups of one block per local
    device, each group one sharded call of ``evaluate_group(params (G·BLOCK,)) → (G·BLOCK,
    k)``; then gathered over the processes."""
    from .simulate import shard_batch

    mine, blocks, processes = _blocks_of_this_process(n)
    devices = jax.local_devices()
    varied = _varied(samples)
    padded = blocks * BLOCK
    filled = {k: np.concatenate([v, np.repeat(v[-1:], padded - n)]) for k, v in varied.items()}
    per_process = -(-blocks // processes)
    local = np.full((per_process * BLOCK, len(names)), np.nan)
    for start in range(0, len(mine), len(devices)):
        real = mine[start:start + len(devices)]
        group = real + [real[-1]] * (len(devices) - len(real))  # whole groups only
        rows = np.concatenate([np.arange(b * BLOCK, (b + 1) * BLOCK) for b in group])
        chunk = samples.replace(**{k: v[rows] for k, v in filled.items()})
        values = np.asarray(evaluate_group(shard_batch(chunk, devices=devices)))
        # block real[j] is this process's block number start + j
        local[start * BLOCK:(start + len(real)) * BLOCK] = values[:len(real) * BLOCK]
    if processes > 1:
        from jax.experimental import multihost_utils

        gathered = np.asarray(multihost_utils.process_allgather(local))  # (P, per·BLOCK, k)
    else:
        gathered = local[None]
    out = np.empty((padded, len(names)))
    for p in range(processes):
        for slot, b in enumerate(range(p, blocks, processes)):
            out[b * BLOCK:(b + 1) * BLOCK] = gathered[p, slot * BLOCK:(slot + 1) * BLOCK]
    return out[:n]


def certify(design: LoopDesign | Any, samples: Params, *,
            limits: Mapping[str, float] | None = None, plant: str | Plant | None = None,
            max_samples: float = MAX_STATE_SAMPLES) -> Certificate:
    """Run ``design`` on every plant of ``samples`` (a batched :class:`Params`, e.g. from
    :func:`draw_plants`) and return the :class:`Certificate`.

    A :class:`LoopDesign` is simulated in closed loop for ``design.horizon`` s (metrics
    :data:`LOOP_METRICS`, default limits: none); a :class:`~sysid.shaping.Shaper` is judged
    by its residual vibration [% of the unshaped] at each plant's arm mode
    (``residual_vibration_pct``). ``limits`` {metric: upper limit} is the specification a
    plant meets. The loop's work (plants × samples × states) is bounded by
    ``max_samples`` per call of :data:`BLOCK` plants per device."""
    varied = _varied(samples)
    if not varied:
        raise ArgumentError("samples: no parameter varies (give a batched Params, e.g. "
                            "from draw_plants)", argument="samples")
    n = {v.size for v in varied.values()}
    if len(n) != 1:
        raise ArgumentError("samples: the varied parameters differ in length",
                            argument="samples")
    n = n.pop()
    limits = dict(limits or {})
    if isinstance(design, LoopDesign):
        names, evaluate, kind = LOOP_METRICS, _loop_evaluator(design, plant, max_samples), \
            "closed loop"
    else:
        names, evaluate, kind = SHAPER_METRICS, _shaper_evaluator(design, plant), "shaper"
    unknown = sorted(set(limits) - set(names))
    if unknown:
        raise ArgumentError(f"limits: {unknown[0]!r} is not one of {names}", argument="limits")
    values = _evaluate(samples, n, evaluate, names)
    metrics = {name: values[:, i] for i, name in enumerate(names)}
    meets = np.ones(n, dtype=bool)
    for name, limit in limits.items():
        meets &= metrics[name] <= limit
    return Certificate(kind=kind, metrics=metrics, limits=limits, meets=meets,
                       params=varied, devices=len(jax.devices()),
                       processes=jax.process_count())


def _loop_evaluator(design: LoopDesign, plant, max_samples: float):
    from .control import closed_loop, loop_metrics, step_reference

    plant = get_plant(plant if plant is not None else design.plant)
    reference = step_reference(math.radians(design.step_deg), design.horizon, design.dt,
                               shaper=design.shaper, plant=plant)
    check_work(float(BLOCK) * len(jax.local_devices()) * reference.shape[-1]
               * plant.n_states, what=f"{BLOCK} closed loops of {reference.shape[-1]} "
               "samples per device", argument="horizon", limit=max_samples)
    gains = np.asarray(design.gains, dtype=float)
    pair = {}
    if design.feedforward is not None:
        u_ff, x_ref = (np.asarray(v, dtype=float) for v in (design.feedforward,
                                                            design.state_reference))
        if x_ref.ndim != 2 or x_ref.shape != (u_ff.size, plant.n_states):
            raise ArgumentError(f"the design's x_ref needs one row of the {plant.n_states} "
                                f"states of {plant.spec} per u_ff sample, got {x_ref.shape}",
                                argument="design")
        held = np.minimum(np.arange(reference.shape[-1]), u_ff.size - 1)  # last entry held
        pair = dict(feedforward=u_ff[held], state_reference=x_ref[held])

    def evaluate(params):
        loop = closed_loop(params, gains, reference, plant=plant, dt=design.dt,
                           vmax=design.vmax, method=design.method, velocity=design.velocity,
                           integral_zone=design.integral_zone, **pair)
        m = loop_metrics(loop)
        settling = np.where(np.isnan(m.tip_settling_s), np.inf, m.tip_settling_s)
        return np.stack([settling, m.tip_overshoot_pct, m.max_alpha_deg, m.max_voltage], -1)

    return evaluate


def _shaper_evaluator(shaper, plant):
    from .shaping import Shaper, arm_mode, residual_vibration

    if not isinstance(shaper, Shaper):
        raise ArgumentError("design must be a LoopDesign or a Shaper", argument="design")

    def evaluate(params):
        wn, zeta = arm_mode(params, plant=plant)
        return 100.0 * np.asarray(residual_vibration(shaper, wn, zeta))[:, None]

    return evaluate
