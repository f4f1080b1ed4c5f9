"""Exact zero-order-hold discretisation and the blocked recursion x_{k+1} = Ad x_k + Bd u_k.

The recursion is evaluated in blocks of L samples so that nearly all work is one matrix
product with the result in its final layout: the state at step i of block b is
Ad^i s_b + Σ_{j<i} Ad^{i−1−j} Bd u_{b,j}, i.e. the row [s_b, u_b] (n + L) times a fixed
(n + L) × (L·n) matrix of matrix powers and Markov parameters (or (n + L) × (L·p) for p
outputs y = C x). Only the block starts s_b are chained sequentially, nb = N / L steps on the
whole batch with the batch along the minor axis (small float64 scans are slow on CPU, jax
issue 36799).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .params import Params
from .plants import Plant, get_plant


def zoh_matrices(A: ArrayLike, B: ArrayLike, dt: ArrayLike) -> tuple[Array, Array]:
    """Exact ZOH discretisation of ẋ = A x + B u: ``Ad`` (..., n, n) = e^{A dt} and ``Bd``
    (..., n, m) = ∫₀^dt e^{A s} ds · B, from one matrix exponential of [[A, B], [0, 0]]·dt."""
    A, B = jnp.asarray(A), jnp.asarray(B)
    n, m = A.shape[-1], B.shape[-1]
    batch = jnp.broadcast_shapes(A.shape[:-2], B.shape[:-2])
    top = jnp.concatenate([jnp.broadcast_to(A, batch + (n, n)),
                           jnp.broadcast_to(B, batch + (n, m))], -1)
    augmented = jnp.concatenate([top, jnp.zeros(batch + (m, n + m), top.dtype)], -2) * dt
    e = expm(augmented)
    return e[..., :n, :n], e[..., :n, n:]


_TAYLOR_DEGREE, _TAYLOR_NORM, _MAX_SQUARINGS = 24, 2.0, 24
"""expm's Taylor series: degree 24 on a matrix scaled to L1 norm ≤ 2 has a truncation
error below 2²⁵/25! ≈ 2e-18 relative (degree 14 at norm ≤ 0.5 is as accurate and as fast,
but squares more often, which a finite-difference check of a stiff link mode could see)."""


def _matmul(a: Array, b: Array) -> Array:
    """a @ b over the leading axes, as elementwise products (see :func:`_block_operators`)."""
    return sum(a[..., :, k, None] * b[..., None, k, :] for k in range(a.shape[-1]))


def expm(m: ArrayLike) -> Array:
    """Matrix exponential of (..., k, k) by scaling and squaring a degree-24 Taylor series.

    Each matrix is scaled by 2^−s to L1 norm ≤ 2 and squared s times; the squarings are a
    fixed 24 steps that each matrix takes or skips, so the batch needs no branches.
    ``jax.scipy.linalg.expm`` under a batch evaluates all five of its Padé branches and 16
    squarings with batched dots and a batched solve: 6 ms for 1024 5 × 5 matrices against
    1.3 ms here, as accurate against scipy (1e-15 relative at norms up to 1, 1e-12 at 64;
    a norm past 2·2²⁴ gives NaN, as jax's does past its squaring limit).
    """
    m = jnp.asarray(m)
    norm = jnp.max(jnp.sum(jnp.abs(m), -2), -1)
    squarings = jnp.maximum(0.0, jnp.ceil(jnp.log2(norm / _TAYLOR_NORM)))
    scaled = m / (2.0 ** jnp.minimum(squarings, _MAX_SQUARINGS))[..., None, None]
    eye = jnp.broadcast_to(jnp.eye(m.shape[-1], dtype=m.dtype), m.shape)

    def horner(result, k):  # I + X (I + X/2 (I + X/3 (…)))
        return eye + _matmul(scaled, result) / k, None

    def square(result, i):
        return jnp.where((i < squarings)[..., None, None], _matmul(result, result), result), None

    # scans rather than unrolled loops: the same speed, and a small graph to differentiate
    # (unrolled, a reverse-mode gradient of a simulation took 50 s to compile)
    degrees = jnp.arange(_TAYLOR_DEGREE, 0, -1, dtype=m.dtype)
    result, _ = jax.lax.scan(horner, eye, degrees)
    result, _ = jax.lax.scan(square, result, jnp.arange(_MAX_SQUARINGS, dtype=m.dtype))
    return jnp.where((squarings > _MAX_SQUARINGS)[..., None, None], jnp.nan, result)


def discretize(params: Params, dt: ArrayLike, *, plant: str | Plant | None = None
               ) -> tuple[Array, Array]:
    """Exact ZOH discretisation (:func:`zoh_matrices`) of the plant's linear model about its
    rest state: ``Ad`` (..., n, n) and ``Bd`` (..., n). Compiled once per plant and shape:
    called outside a trace, the expm's scans would otherwise be compiled on every call
    (0.2–0.5 s each, measured)."""
    return _discretize(params, dt, get_plant(plant))


@functools.partial(jax.jit, static_argnames="plant")
def _discretize(params: Params, dt: ArrayLike, plant: Plant) -> tuple[Array, Array]:
    lin = plant.linear_model(params, gravity=True)
    ad, bd = zoh_matrices(lin.A, lin.B, dt)
    return ad, bd[..., 0]


def block_length(n: int) -> int:
    """Block length L for ``n`` samples: about 16–32, a divisor of ``n`` when one is near."""
    if n <= 32:
        return n
    for length in (25, 20, 24, 16, 32, 30, 28, 18, 22, 26, 27, 21, 19, 17, 23, 29, 31):
        if n % length == 0:
            return length
    return 24


def _block_operators(ad: Array, bd: Array, length: int) -> tuple[Array, Array, Array]:
    """Ad^i (P, L, n, n) and Ad^i Bd (P, L, n) for i < L, and Ad^L (P, n, n).

    Written as elementwise products over the parameter batch: XLA's CPU batched dot of
    many tiny matrices is several times slower (measured: 8 ms against 1–2 ms for P = 1024,
    L = 25, n = 4).
    """
    size = ad.shape[-1]

    def next_power(power, _):
        return _matmul(power, ad), power

    eye = jnp.broadcast_to(jnp.eye(size, dtype=ad.dtype), ad.shape)
    ad_block, powers = jax.lax.scan(next_power, eye, None, length=length)
    powers = jnp.moveaxis(powers, 0, 1)
    return powers, jnp.sum(powers * bd[:, None, None, :], -1), ad_block


def _block_starts(markov: Array, ad_block: Array, u_blocks: Array, x0: Array) -> Array:
    """The states s_b (B, nb, n) at the start of each block, chained from ``x0`` (B, n)."""
    if markov.shape[0] == 1:
        ends = jnp.einsum("jr,bnj->bnr", markov[0, ::-1], u_blocks)
    else:
        ends = jnp.einsum("bjr,bnj->bnr", markov[:, ::-1], u_blocks)
    # ends[b, k]: the block's end state from a zero start, Σ_j Ad^{L-1-j} Bd u_{k,j}
    return _chain(jnp.moveaxis(ad_block, 0, -1), ends, x0)


def _chain(a_block: Array, ends: Array, x0: Array) -> Array:
    """Block starts (B, nb, n): s_0 = ``x0`` (B, n), s_{k+1} = Ad^L s_k + ends[:, k], with
    ``a_block`` Ad^L as (n, n, P) and ``ends`` (B, nb, n); the batch rides the minor axis."""
    size = a_block.shape[0]

    def step(start, end):  # start, end (n, B)
        return jnp.stack([sum(a_block[r, c] * start[c] for c in range(size))
                          for r in range(size)]) + end, start

    _, starts = jax.lax.scan(step, x0.T, jnp.transpose(ends, (1, 2, 0)))  # (nb, n, B)
    return jnp.transpose(starts, (2, 0, 1))


def _forced(markov: Array, length: int) -> Array:
    """(P, L_i, L_j, ·): the response at step i of a block to the input u_j in it."""
    lag = jnp.arange(length)[:, None] - 1 - jnp.arange(length)[None, :]
    return jnp.where((lag >= 0)[None, :, :, None], markov[:, jnp.clip(lag, 0, None)], 0.0)


def _blocked_product(starts: Array, u_blocks: Array, rhs: Array, n: int) -> Array:
    """[s_b, u_b] (B, nb, n+L) times ``rhs`` (P, n+L, L·q), as (B, N, q)."""
    batch, n_blocks, length = u_blocks.shape
    lhs = jnp.concatenate([starts, u_blocks], -1)
    if rhs.shape[0] == 1:
        out = lhs.reshape(-1, lhs.shape[-1]) @ rhs[0]
    else:
        out = jnp.matmul(lhs, rhs)
    out = out.reshape(batch, n_blocks * length, -1)
    return out if n_blocks * length == n else out[:, :n]


def _blocks(ad: Array, bd: Array, u: Array, x0: Array):
    length = block_length(u.shape[-1])
    n_blocks = -(-u.shape[-1] // length)
    u_blocks = jnp.pad(u, ((0, 0), (0, n_blocks * length - u.shape[-1])))
    u_blocks = u_blocks.reshape(u.shape[0], n_blocks, length)
    powers, markov, ad_block = _block_operators(ad, bd, length)
    return u_blocks, powers, markov, _block_starts(markov, ad_block, u_blocks, x0)


def zoh_states(ad: Array, bd: Array, u: Array, x0: Array) -> Array:
    """States (B, N, n) of x_{k+1} = Ad x_k + Bd u_k from ``x0`` (B, n) under ``u`` (B, N);
    ``ad`` (P, n, n), ``bd`` (P, n) with P ∈ {1, B}."""
    size = ad.shape[-1]
    u_blocks, powers, markov, starts = _blocks(ad, bd, u, x0)
    length = u_blocks.shape[-1]
    rhs = jnp.concatenate([jnp.swapaxes(powers, -1, -2).transpose(0, 2, 1, 3),
                           _forced(markov, length).transpose(0, 2, 1, 3)], 1)
    return _blocked_product(starts, u_blocks, rhs.reshape(-1, size + length, length * size),
                            u.shape[-1])


def zoh_outputs(ad: Array, bd: Array, output_matrix: Array, u: Array, x0: Array) -> Array:
    """Outputs y = C x (B, N, p) of the same recursion without forming the states;
    ``output_matrix`` C (P, p, n). The product is (n + L) × (L·p) instead of (L·n) wide."""
    size = ad.shape[-1]
    u_blocks, powers, markov, starts = _blocks(ad, bd, u, x0)
    length = u_blocks.shape[-1]
    c_powers = jnp.einsum("pon,pinc->pcio", output_matrix, powers)  # (P, n, L, p): C Ad^i
    c_markov = jnp.einsum("pon,pin->pio", output_matrix, markov)
    c_forced = _forced(c_markov, length).transpose(0, 2, 1, 3)  # (P, L_j, L_i, p)
    rhs = jnp.concatenate([c_powers, c_forced], 1)
    outputs = output_matrix.shape[-2]
    return _blocked_product(starts, u_blocks, rhs.reshape(-1, size + length, length * outputs),
                            u.shape[-1])


def zoh_response(ad: Array, b: Array, drives: Array, x0: Array,
                 output_matrix: Array | None = None) -> Array:
    """States (B, N, n), or with ``output_matrix`` C (p, n) the outputs C x (B, N, p), of
    x_{k+1} = Ad x_k + B w_k from ``x0`` (B, n) under the drives ``w`` (B, N, q): one system,
    ``ad`` (n, n) and ``b`` (n, q), shared by the whole batch and driven through q inputs.

    The multi-input form of :func:`zoh_states`: its operators (the powers Ad^i, i < L, and
    the Markov parameters Ad^i B) are built once, not once per input, so q inputs cost one
    (n + L·q) × (L·p) product. It runs the one-step predictor, whose inputs are u and each
    measured channel (:func:`~sysid.prediction.linear_predictor`)."""
    size = ad.shape[-1]
    batch, samples, width = drives.shape
    length = block_length(samples)
    n_blocks = -(-samples // length)
    blocks = jnp.pad(drives, ((0, 0), (0, n_blocks * length - samples), (0, 0)))
    blocks = blocks.reshape(batch, n_blocks, length, width)
    powers, _, ad_block = _block_operators(ad[None], jnp.zeros((1, size), ad.dtype), length)
    powers, ad_block = powers[0], ad_block[0]  # (L, n, n), (n, n)
    markov = jnp.einsum("irc,cq->irq", powers, b)  # (L, n, q): Ad^i B
    ends = jnp.einsum("jrq,bkjq->bkr", markov[::-1], blocks)  # a block's end from rest
    starts = _chain(ad_block[..., None], ends, x0)  # (B, nb, n)
    rows = jnp.eye(size, dtype=ad.dtype) if output_matrix is None else output_matrix
    outputs = rows.shape[0]
    c_powers = jnp.einsum("on,inc->cio", rows, powers)  # (n, L, p): C Ad^i
    c_markov = jnp.einsum("on,inq->iqo", rows, markov)  # (L, q, p): C Ad^i B
    lag = jnp.arange(length)[:, None] - 1 - jnp.arange(length)[None, :]  # i − 1 − j
    forced = jnp.where((lag >= 0)[:, :, None, None], c_markov[jnp.clip(lag, 0, None)], 0.0)
    forced = forced.transpose(1, 2, 0, 3)  # (L_j, q, L_i, p): step i's response to w_j
    rhs = jnp.concatenate([c_powers.reshape(size, length * outputs),
                           forced.reshape(length * width, length * outputs)])
    lhs = jnp.concatenate([starts, blocks.reshape(batch, n_blocks, length * width)], -1)
    out = (lhs.reshape(-1, lhs.shape[-1]) @ rhs).reshape(batch, n_blocks * length, outputs)
    return out[:, :samples]
