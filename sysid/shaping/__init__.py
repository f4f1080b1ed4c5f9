r"""Input shapers: closed forms, exact EI shapers, residual vibration and gradient design.

A shaper is a train of impulses {(Aᵢ, tᵢ)}, t₁ = 0, ΣAᵢ = 1, convolved with a reference or
voltage command. For a plant mode (ω [rad/s], ζ) its residual vibration, in the
Singer–Seering convention of SHAPING.md (relative to one unit impulse at the last impulse
time tₙ), is

    V(ω, ζ) = |Σᵢ Aᵢ e^{−ζ ω (tₙ − tᵢ)} e^{j ω_d tᵢ}|,   ω_d = ω √(1 − ζ²).

Layers:

- :class:`Shaper`, an immutable PyTree, and its constructors :func:`zv`, :func:`zvd`,
  :func:`zvdd` (closed forms), :func:`ei`, :func:`ei2`, :func:`umzv` (damped forms found by
  solving their defining equations with Newton's method), :func:`convolve` and
  :func:`multimode` (one single-mode shaper per mode, convolved);
- :func:`residual_vibration` (jnp, broadcasting, differentiable), :func:`insensitivity`,
  :func:`vibration_band`, :func:`sensitivity_curve`;
- the designers :func:`design` (worst case over frequency bands), :func:`robust` (worst case
  over sampled modes) and :func:`shortest` (specified insensitivity): an epigraph
  formulation solved by SLSQP with jax derivatives and an exchange of the worst frequencies,
  so that the result's *true* worst case (checked on a fine grid refined to each local
  maximum) is the optimised one;
- :func:`shape_command`, :func:`oscillatory_modes` (every lightly damped pole pair of a
  plant: one for ``flexjoint``, N for ``flexlink:N``), :func:`arm_mode` (the least-damped
  of them), :func:`draw_params` and :func:`residual_arm_vibration`: applying a shaper to a
  sampled command and judging it by the motion of every mode of the simulated plant.

Float64 is recommended (``jax.config.update("jax_enable_x64", True)`` before any array is
made); ``import sysid`` does not change it. In float32 the solves and designs stop at about
1e-6 relative accuracy.
"""

from ..errors import ShapingError as ShapingError
from ._design import ShaperDesign as ShaperDesign
from ._design import design as design
from ._design import robust as robust
from ._design import shortest as shortest
from ._plant import ArmVibration as ArmVibration
from ._plant import arm_mode as arm_mode
from ._plant import draw_params as draw_params
from ._plant import oscillatory_modes as oscillatory_modes
from ._plant import residual_arm_vibration as residual_arm_vibration
from ._plant import shape_command as shape_command
from ._shapers import DEFAULT_VTOL as DEFAULT_VTOL
from ._shapers import Shaper as Shaper
from ._shapers import convolve as convolve
from ._shapers import damped_period as damped_period
from ._shapers import ei as ei
from ._shapers import ei2 as ei2
from ._shapers import multimode as multimode
from ._shapers import residual_vibration as residual_vibration
from ._shapers import umzv as umzv
from ._shapers import zv as zv
from ._shapers import zvd as zvd
from ._shapers import zvdd as zvdd
from ._vibration import Excitation as Excitation
from ._vibration import SensitivityCurve as SensitivityCurve
from ._vibration import excitation as excitation
from ._vibration import insensitivity as insensitivity
from ._vibration import sensitivity_curve as sensitivity_curve
from ._vibration import vibration_band as vibration_band
from ._vibration import worst_vibration as worst_vibration
