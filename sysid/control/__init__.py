r"""Full-state feedback as the rig runs it: a sampled, saturated loop, and its baselines.

Every entry point takes ``plant=`` (a :class:`~sysid.plants.Plant` or a spec such as
``"flexlink:2"``; default ``"flexjoint"``) and reads the state size n, the state and output
names and the hub indices from it; nothing here assumes a layout.

The law is u_k = clip(K (x_ref,k − x̂_k), −vmax, vmax) with K (n,) and x_ref,k the hub
reference θ_ref,k on the plant's ``hub_position`` and 0 elsewhere, computed at each sample
t_k = k·dt and held until t_{k+1} (zero-order hold). The plant receives the command as
:func:`~sysid.simulate.effective_input` describes it: delayed by ``params.delay`` d samples
(a d-sample buffer in the loop, zeros before the start) plus the bias ``params.u0`` [V].
x̂_k is the state, or with ``velocity="filtered"`` the plant's
:meth:`~sysid.plants.Plant.state_guess` from its measured channels y_m = C_m x (the rows of
C named by ``plant.measured``) and their rates from the rig's "dirty derivative": a
second-order high-pass ω_c² s / (s² + 2ζ ω_c s + ω_c²) on each measured channel (MODEL.md §8),
discretised exactly for a held input, so the rate estimate at t_k has seen the channels up
to t_{k−1}. The plant is the exact ZOH discretisation of the linear model, or the nonlinear
model integrated with diffrax's Tsit5 tableau (fixed sub-steps per sample, each step's
embedded error estimate checked; the tolerances default to
:data:`~sysid.tolerances.LOOP_TOLERANCES`). Everything is jit-, vmap- and grad-compatible
and batched over parameter samples and gains.

MODEL.md writes u = −K x; with x_ref = 0 that is the same K.

Layout:

- ``_loop.py``: the sampled closed loop — :class:`ClosedLoop`, :func:`closed_loop` (the
  dirty-derivative filter, the nonlinear step, the jitted loop), :func:`step_reference`,
  :class:`LoopMetrics` and :func:`loop_metrics`, ``METHODS``, ``VELOCITIES``, ``ADAPTIVE``;
- ``_design.py``: the classical designs — :func:`lqr_weights`, :func:`lqr`, :func:`place`,
  :func:`loop_mode` — and :func:`grid_samples`, the parameter grid of a robust design;
- ``_loss.py``: the differentiable objective of the tuning (limits, the optimisation
  vector, the sampled loop matrix with its delay line, the jitted loss and gradient);
- ``_tune.py``: :func:`tune`, :class:`TuneResult` and the named steps of the search;
- ``_bound.py``: :func:`time_bound` and :class:`TimeBound`, the shortest settling time any
  input within ±vmax reaches on the sampled plant (a linear program), the yardstick every
  design is measured against;
- ``_data.py``: :func:`closed_loop_log`, the log a lab records in closed loop (a random hub
  torque, noisy quantised encoders feeding the controller), for closed-loop identification.
"""

from ._bound import TimeBound as TimeBound
from ._bound import time_bound as time_bound
from ._data import closed_loop_log as closed_loop_log
from ._design import grid_samples as grid_samples
from ._design import loop_mode as loop_mode
from ._design import lqr as lqr
from ._design import lqr_weights as lqr_weights
from ._design import place as place
from ._loop import ADAPTIVE as ADAPTIVE
from ._loop import INTEGRAL_ZONE as INTEGRAL_ZONE
from ._loop import METHODS as METHODS
from ._loop import VELOCITIES as VELOCITIES
from ._loop import ClosedLoop as ClosedLoop
from ._loop import LoopMetrics as LoopMetrics
from ._loop import closed_loop as closed_loop
from ._loop import feedforward_pair as feedforward_pair
from ._loop import loop_metrics as loop_metrics
from ._loop import step_reference as step_reference
from ._tune import TuneResult as TuneResult
from ._tune import tune as tune
