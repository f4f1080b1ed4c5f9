"""The time bound (:func:`sysid.control.time_bound`): the returned input meets every
constraint when replayed by the package's simulator, no input settles a sample sooner (an LP
of another formulation, with the states as variables, says so), and the bound behaves as
the physics says under a delay, a sign flip and a shared input."""

import math

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

import sysid
from sysid import control
from sysid.zoh import discretize

Q = sysid.load_params("quanser2010")
DT = 0.002
STEP = math.radians(20.0)
MAX_ALPHA = math.radians(3.0)


@pytest.fixture(scope="module")
def nominal():
    return control.time_bound(Q)


def replay(params, bound, seconds=6.0):
    """Tip and deflection [rad] of ``params`` driven by the bound's input then its hold."""
    n = round(seconds / DT)
    u = np.concatenate([bound.u, np.full(n - len(bound.u), bound.u_hold)])
    trajectory = sysid.simulate(params, u, dt=DT)
    return np.asarray(trajectory.output("tip")), np.asarray(trajectory.output("alpha"))


def meets(tip, alpha, settle_index, *, max_alpha=MAX_ALPHA, overshoot=0.02, slack=1e-6):
    in_band = np.abs(tip[settle_index:] - STEP) <= 0.02 * STEP + slack
    return (bool(in_band.all()) and tip.max() <= (1 + overshoot) * STEP + slack
            and np.abs(alpha).max() <= max_alpha + slack)


def states_as_variables_lp(params, settle_index, *, inputs=250, horizon=300, hold=0.0):
    """Feasibility of settling by sample ``settle_index``, written independently of the
    package: the states x_1..x_N [deg] are LP variables tied by x_{k+1} = Ad x_k + Bd u_k,
    the input is free for ``inputs`` samples and then ``hold`` V. A horizon shorter than
    the package's only relaxes the problem, so its infeasibility proves the package's."""
    ad, bd = (np.asarray(m) for m in discretize(params, DT))
    bd = bd * 180 / math.pi
    n = ad.shape[0]
    columns = inputs + horizon * n
    # dynamics rows: x_{k+1} - Ad x_k - Bd u_k = Bd * hold for the held samples
    x_part = sp.eye(horizon * n) - sp.kron(sp.eye(horizon, k=-1), sp.csr_matrix(ad))
    u_part = sp.kron(sp.eye(horizon, inputs), sp.csr_matrix(bd[:, None]))
    a_eq = sp.hstack([-u_part, x_part]).tocsr()
    b_eq = np.concatenate([np.zeros(inputs * n), np.tile(bd * hold, horizon - inputs)])

    def pick(row, samples):  # row · x_k for each k in samples (k = 1 … horizon)
        picks = sp.csr_matrix((np.ones(len(samples)), (np.arange(len(samples)),
                                                       np.asarray(samples) - 1)),
                              shape=(len(samples), horizon))
        return sp.hstack([sp.csr_matrix((len(samples), inputs)),
                          sp.kron(picks, sp.csr_matrix(np.asarray(row)[None]))])

    every = np.arange(1, horizon + 1)
    band = np.arange(settle_index, horizon + 1)
    tip, alpha = np.array([1.0, 1, 0, 0]), np.array([0.0, 1, 0, 0])
    target = math.degrees(STEP)
    a_ub = sp.vstack([pick(tip, every), pick(-tip, band), pick(alpha, every),
                      pick(-alpha, every)]).tocsr()
    b_ub = np.concatenate([np.full(horizon, 1.02 * target), np.full(len(band), -0.98 * target),
                           np.full(2 * horizon, 3.0)])
    result = linprog(np.zeros(columns), A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq,
                     bounds=[(-10, 10)] * inputs + [(None, None)] * (horizon * n),
                     method="highs-ipm")
    assert result.status in (0, 2), result.message
    return result.status == 0


def test_nominal_bound_is_met_by_its_input_and_no_input_settles_sooner(nominal):
    settle = round(nominal.settling_s / DT)
    assert nominal.settling_s == pytest.approx(settle * DT)
    assert 0.15 < nominal.settling_s < 0.231  # below the tuned design's 0.231 s (issue 17)
    assert np.abs(nominal.u).max() <= 10 + 1e-9
    assert nominal.u_hold == 0.0  # the hub integrates: rest needs zero voltage
    tip, alpha = replay(Q, nominal)
    assert meets(tip, alpha, settle)
    assert not meets(tip, alpha, settle - 1)
    assert nominal.checked_to_s == pytest.approx(4 * nominal.horizon_s)
    assert states_as_variables_lp(Q, settle)  # the relaxation is feasible where we are
    assert not states_as_variables_lp(Q, settle - 1)


def test_the_deflection_limit_costs_time_and_binds(nominal):
    free = control.time_bound(Q, max_alpha=None)
    assert free.settling_s < 0.7 * nominal.settling_s
    tip, alpha = replay(Q, free)
    assert meets(tip, alpha, round(free.settling_s / DT), max_alpha=math.inf)
    assert np.abs(alpha).max() > math.radians(3.0)  # the unconstrained move swings further
    assert math.isinf(free.max_alpha) and free.to_dict()["max_alpha_deg"] is None


def test_an_overshoot_limit_looser_than_the_band_still_settles_in_the_band(nominal):
    loose = control.time_bound(Q, max_overshoot=0.05)
    assert loose.settling_s <= nominal.settling_s
    tip, alpha = replay(Q, loose)
    assert meets(tip, alpha, round(loose.settling_s / DT), overshoot=0.05)
    assert loose.checked_to_s == pytest.approx(4 * loose.horizon_s)


def test_sign_and_delay_act_as_the_physics_says(nominal):
    assert control.time_bound(Q, step=-STEP).settling_s == pytest.approx(nominal.settling_s)
    delayed = control.time_bound(Q.replace(delay=3))
    assert delayed.settling_s == pytest.approx(nominal.settling_s + 3 * DT)


def test_a_bias_is_cancelled_by_the_hold():
    biased = control.time_bound(Q.replace(u0=0.3))
    assert biased.u_hold == pytest.approx(-0.3)
    tip, alpha = replay(Q.replace(u0=0.3), biased)
    assert meets(tip, alpha, round(biased.settling_s / DT))


def test_one_input_for_two_plants_is_slower_than_each_and_meets_both(nominal):
    pair = Q.replace(Ks=np.array([0.8, 1.2]) * Q.Ks)
    shared = control.time_bound(pair)
    assert shared.plants == 2
    singles = [control.time_bound(Q.replace(Ks=f * Q.Ks)).settling_s for f in (0.8, 1.2)]
    assert shared.settling_s >= max(singles) - 1e-12
    settle = round(shared.settling_s / DT)
    for factor in (0.8, 1.2):
        assert meets(*replay(Q.replace(Ks=factor * Q.Ks), shared), settle)


def test_the_bound_as_json_and_as_a_ratio(nominal):
    document = nominal.to_dict()
    assert document["settling_s"] == nominal.settling_s
    assert document["step_deg"] == pytest.approx(20.0)
    assert len(document["u"]) == len(nominal.u)
    assert nominal.ratio(2 * nominal.settling_s) == pytest.approx(2.0)
    assert math.isnan(nominal.ratio(math.inf))


@pytest.mark.parametrize("kwargs, argument", [
    (dict(band=0.0), "band"), (dict(band=1.5), "band"), (dict(step=0.0), "step"),
    (dict(dt=-1.0), "dt"), (dict(vmax=math.nan), "vmax"), (dict(max_alpha=-1.0), "max_alpha"),
    (dict(max_input_horizon=0.1), "max_input_horizon"), (dict(tail=0.0), "tail"),
])
def test_bad_arguments_name_the_argument(kwargs, argument):
    with pytest.raises(sysid.ArgumentError) as caught:
        control.time_bound(Q, **kwargs)
    assert caught.value.argument == argument


def test_an_oversized_problem_is_refused_before_it_is_built():
    with pytest.raises(sysid.WorkLimitError):
        control.time_bound(Q, dt=1e-5)
    with pytest.raises(sysid.ArgumentError, match="biases"):
        control.time_bound(Q.replace(u0=np.array([0.0, 0.5])))
