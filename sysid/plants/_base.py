"""The plant protocol: what every model structure tells the simulator, the fit, the analysis,
the shaper designer and the controller designer.

A plant is an immutable :class:`equinox.Module` (its structure, e.g. the number of link modes,
as static fields) whose methods are pure functions of a :class:`~sysid.params.Params` record
and of states, inputs and outputs; no module outside ``sysid.plants`` hard-codes a state
size, a channel layout or an index. A new structure is a subclass implementing the abstract
members; nothing else in the package needs to change (``tests/test_plants.py`` runs a
2-state DC motor defined only in the test through simulate, fit and LQR).

Array conventions: a state ``x`` has shape (..., n) with n = ``len(state_names)``; an output
``y`` (..., p) with p = ``len(output_names)``; a voltage ``u`` (...). :meth:`rates` takes and
returns the state on the *leading* axis, (n, ...), so a simulator can keep a batch on the
minor axis (vectorised per component, jax issue 36799); :meth:`vector_field` is the same
function with the usual trailing state axis.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ..errors import ParamsError
from ..params import PARAM_NAMES, Params


class LinearModel(eqx.Module):
    """Continuous-time state space ẋ = A x + B V, y = C x + D V.

    Shapes: ``A`` (..., n, n), ``B`` (..., n, 1), ``C`` (..., p, n), ``D`` (p, 1); leading
    axes follow the parameter batch. ``state_names`` and ``output_names`` label the columns
    of A and the rows of C.
    """

    A: Array
    B: Array
    C: Array
    D: Array
    state_names: tuple[str, ...] = eqx.field(
        static=True, default=("theta", "alpha", "theta_dot", "alpha_dot"))
    output_names: tuple[str, ...] = eqx.field(static=True, default=("theta", "alpha", "tip"))


class Plant(eqx.Module):
    """A model structure: the abstract base every plant implements.

    Members a subclass provides:

    - ``spec`` — the string that selects it (``"flexjoint"``, ``"flexlink:2"``);
    - ``state_names`` (n,), ``output_names`` (p,), ``measured`` — the outputs a log records
      and the fit compares, in the order of its residual channels;
    - ``param_names`` — the :class:`~sysid.params.Params` fields the plant reads; those
      that are optional there (link modes) must then be present;
    - ``hub_position`` / ``hub_rate`` — the state indices of the driven coordinate and its
      rate (the reference a controller tracks, the drift a fit watches);
    - :meth:`coefficients` and :meth:`rates` — the vector field, split so that the
      parameter algebra is done once per simulation;
    - :meth:`output_matrix` — the linear output map C (p, n): y = C x.

    Members with a default: :meth:`linear_model` (``jax.jacfwd`` of the vector field at
    :meth:`rest_state`; plants with a closed form override it and test the two equal),
    :meth:`energy` (NotImplementedError), :meth:`state_guess` (outputs copied into
    the states of the same name, the rest 0).
    """

    @property
    @abc.abstractmethod
    def spec(self) -> str:
        """The spec string that selects this plant."""

    @property
    @abc.abstractmethod
    def state_names(self) -> tuple[str, ...]:
        """The names of the state components, in order (n,)."""

    @property
    @abc.abstractmethod
    def output_names(self) -> tuple[str, ...]:
        """The names of the outputs, the rows of C (p,)."""

    @property
    @abc.abstractmethod
    def measured(self) -> tuple[str, ...]:
        """The outputs a log records and the fit compares, in residual order."""

    @property
    @abc.abstractmethod
    def param_names(self) -> tuple[str, ...]:
        """The :class:`~sysid.params.Params` fields the plant reads."""

    @property
    @abc.abstractmethod
    def hub_position(self) -> int:
        """State index of the driven coordinate (the hub angle)."""

    @property
    @abc.abstractmethod
    def hub_rate(self) -> int:
        """State index of the driven coordinate's rate."""

    @property
    def n_states(self) -> int:
        """n, the length of the state vector."""
        return len(self.state_names)

    @property
    def oscillatory_count(self) -> int:
        """How many lightly damped pole pairs the structure has (its flexible modes)."""
        return 0

    @property
    def nonlinear_parameters(self) -> tuple[str, ...]:
        """The parameters that act only in the nonlinear model (absent from
        :meth:`linear_model`), which a fit can move only with ``method="ode"``."""
        return ()

    @property
    def higher_mode_parameters(self) -> tuple[tuple[str, ...], ...]:
        """Per flexible mode beyond the first, the parameters only that mode uses, the first
        of which sets its frequency as √p; :func:`sysid.fit` first fits without them, then
        searches each such mode's frequency (its ``mode_search``). None by default."""
        return ()

    def check_params(self, params: Params, *, source: str = "params") -> None:
        """Raise :class:`~sysid.ParamsError` when a field this plant reads is absent."""
        for name in self.param_names:
            if name not in PARAM_NAMES:
                raise ParamsError(f"{self.spec}: plant reads unknown parameter {name!r}",
                                  argument=name)
            if getattr(params, name) is None:
                raise ParamsError(f"{source}: plant {self.spec} needs parameter {name!r}, "
                                  "which is absent (give it in the parameter file or with "
                                  f"--set {name}=…)", argument=name)

    def consistency(self, params: Params, *, free=None) -> list[str]:
        """Physical relations between the parameters the data cannot check (a scale that
        maps onto two parameters at once): one sentence per broken relation, each a reason
        for a fit's ``"suspect"`` verdict. ``free`` (None: all) names the fitted parameters;
        a relation among fixed ones only is the user's. None by default."""
        return []

    @abc.abstractmethod
    def coefficients(self, params: Params) -> Any:
        """The combinations of parameters :meth:`rates` uses (a PyTree, broadcast over the
        parameter batch)."""

    @abc.abstractmethod
    def rates(self, coefficients: Any, x: Array, u: Array, *, coulomb_smoothing: float
              ) -> Array:
        """dx/dt (n, ...) at the state ``x`` (n, ...) (state on the leading axis) and the
        effective voltage ``u`` (...) [V]."""

    @abc.abstractmethod
    def output_matrix(self, params: Params) -> Array:
        """C (..., p, n) of y = C x (the outputs are linear in the state)."""

    def vector_field(self, params: Params, x: ArrayLike, u: ArrayLike, *,
                     coulomb_smoothing: float = 0.02) -> Array:
        """dx/dt (..., n) at the state ``x`` (..., n) and the effective voltage ``u`` (...)."""
        x = jnp.asarray(x)
        rates = self.rates(self.coefficients(params), jnp.moveaxis(x, -1, 0), jnp.asarray(u),
                           coulomb_smoothing=coulomb_smoothing)
        return jnp.moveaxis(jnp.stack(jnp.broadcast_arrays(*rates)), 0, -1)

    def outputs(self, params: Params, x: ArrayLike) -> Array:
        """y (..., p) = C x for states ``x`` (..., n)."""
        x = jnp.asarray(x)
        return jnp.einsum("...on,...n->...o", self.output_matrix(params), x)

    def rest_state(self, params: Params) -> Array:
        """The state (n,) about which :meth:`linear_model` linearises (hanging rest: 0)."""
        dtype = jnp.result_type(float, *(jnp.asarray(v) for v in jax.tree.leaves(params)))
        return jnp.zeros(self.n_states, dtype)

    def linear_model(self, params: Params, *, gravity: bool = True) -> LinearModel:
        """The linear model about :meth:`rest_state`, by forward-mode autodiff (unbatched
        parameters; a plant with a closed form overrides this). ``gravity`` is accepted for
        the protocol; a plant without gravity ignores it."""
        return self.linearize(params)

    def linearize(self, params: Params, x_eq: ArrayLike | None = None, u_eq: ArrayLike = 0.0,
                  *, coulomb_smoothing: float = 0.02) -> LinearModel:
        """Jacobian linearisation of :meth:`vector_field` about ``(x_eq, u_eq)`` (unbatched
        parameters; ``x_eq`` defaults to :meth:`rest_state`)."""
        x_eq = self.rest_state(params) if x_eq is None else jnp.asarray(x_eq)
        u_eq = jnp.asarray(u_eq, x_eq.dtype)

        def f(x, u):
            return self.vector_field(params, x, u, coulomb_smoothing=coulomb_smoothing)

        A, b = jax.jacfwd(f, argnums=(0, 1))(x_eq, u_eq)
        C = jnp.asarray(self.output_matrix(params), x_eq.dtype)
        return LinearModel(A=A, B=b[:, None], C=C, D=jnp.zeros((C.shape[-2], 1), x_eq.dtype),
                           state_names=self.state_names, output_names=self.output_names)

    def energy(self, params: Params, x: ArrayLike) -> Array:
        """Mechanical energy [J] (...) of states ``x`` (..., n), where the plant defines one."""
        raise NotImplementedError(f"plant {self.spec} defines no energy")

    def state_guess(self, params: Params, y: ArrayLike, y_rate: ArrayLike) -> Array:
        """A starting guess of the state (..., n) from the measured channels ``y`` (..., m)
        and their rates ``y_rate`` (..., m), in the order of :attr:`measured`: each measured
        output that is also a state name is copied (its rate into ``NAME_dot``), the other
        states start at 0."""
        y, y_rate = jnp.asarray(y), jnp.asarray(y_rate)
        parts = []
        for name in self.state_names:
            if name in self.measured:
                parts.append(y[..., self.measured.index(name)])
            elif name.endswith("_dot") and name[:-4] in self.measured:
                parts.append(y_rate[..., self.measured.index(name[:-4])])
            else:
                parts.append(jnp.zeros(y.shape[:-1], y.dtype))
        return jnp.stack(parts, -1)
