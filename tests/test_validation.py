"""Hostile input to the library's entry points: one typed, one-line error naming the culprit.

A catalogue of the cases of the hostile-input audit (shared/audits/hostile-2026-12.md) that the
model, data, simulation, analysis, control, signal and shaping modules must refuse, each with
the exception type, the argument it names and fragments its message must contain; then
positive controls that valid input (batched, traced, at the edge of a law) still works.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sysid
from sysid import analysis, control, shaping, signals
from sysid.errors import ArgumentError, DataError, ParamsError, WorkLimitError
from sysid.params import NAMED_SETS, PARAM_NAMES, PARAM_RANGES, Params, out_of_range, validate
from sysid.simulate import check_dt

P = NAMED_SETS["quanser2010"]
V = NAMED_SETS["thesis_vertical"]
DT = 0.01
ROWS = 20


# --- tiny files ------------------------------------------------------------------------------


def _rows() -> list[str]:
    """20 data rows t,u,theta,alpha of plain decimals (no integer cells to look like a split
    decimal)."""
    return [f"{DT * k:.2f},{0.5 + 0.01 * k:.2f},{0.001 * (k + 1):.3f},{0.002 * (k + 1):.3f}"
            for k in range(ROWS)]


def _csv(tmp_path: Path, rows: list[str] | None = None, name: str = "log.csv") -> Path:
    path = tmp_path / name
    path.write_text("t,u,theta,alpha\n" + "\n".join(_rows() if rows is None else rows) + "\n")
    return path


def _csv_row(tmp_path: Path, index: int, row: str) -> Path:
    rows = _rows()
    rows[index] = row
    return _csv(tmp_path, rows)


def _with_sidecar(tmp_path: Path, text: str) -> Path:
    path = _csv(tmp_path)
    sysid.data.sidecar_path(path).write_text(text)
    return path


def _npz(tmp_path: Path, *, truncate: bool = False, npy: bool = False) -> Path:
    table = np.array([[float(c) for c in row.split(",")] for row in _rows()])
    path = tmp_path / "log.npz"
    if npy:
        with open(path, "wb") as stream:  # np.save to a file object keeps the .npz name
            np.save(stream, table)
        return path
    np.savez(path, t=table[:, 0], u=table[:, 1], theta=table[:, 2], alpha=table[:, 3])
    if truncate:
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    return path


def _params_file(tmp_path: Path, content: str | bytes) -> Path:
    path = tmp_path / "p.json"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


# --- the catalogue ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Case:
    run: Callable[[Path], object]  # called with tmp_path
    error: type[Exception]
    argument: str | None  # what err.argument must be (None: not checked)
    fragments: tuple[str, ...]  # in the message; "{path}" stands for tmp_path


def case(run, error, argument, *fragments):
    return Case(run, error, argument, fragments)


CASES: dict[str, Case] = {
    # Params: the physical laws hold on construction and replace (P03, P03b, P12)
    "P03 replace Ks=-1": case(lambda d: P.replace(Ks=-1.0), ParamsError, "Ks",
                              "parameter 'Ks'", "joint stiffness", "-1.0", "must be > 0"),
    "P03b replace Ks=-1, Jh=-1e-3": case(lambda d: P.replace(Ks=-1.0, Jh=-1e-3), ParamsError,
                                         "Jh", "'Jh'", "hub inertia", "-0.001", "> 0"),
    "P03 construct Ks=-1": case(lambda d: Params(**{**P.to_dict(), "Ks": -1.0}), ParamsError,
                                "Ks", "'Ks'", "-1.0"),
    "P12 Ks=0": case(lambda d: P.replace(Ks=0.0), ParamsError, "Ks", "'Ks'", "got 0.0"),
    "P12 Jl=0": case(lambda d: P.replace(Jl=0.0), ParamsError, "Jl", "'Jl'", "arm inertia",
                     "got 0.0"),
    "P12 modes of a tree_at-built Ks=0": case(
        lambda d: sysid.modes(eqx.tree_at(lambda p: p.Ks, P, 0.0)), ParamsError, "Ks",
        "modes", "'Ks'", "> 0"),
    "P12 critical_voltage of a tree_at-built Jl=0": case(
        lambda d: sysid.critical_voltage(eqx.tree_at(lambda p: p.Jl, V, 0.0)), ParamsError,
        "Jl", "critical_voltage", "'Jl'"),
    "efficiency 0": case(lambda d: P.replace(eta_g=0.0), ParamsError, "eta_g", "'eta_g'",
                         "gearbox efficiency", "(0, 1]", "got 0.0"),
    "efficiency above 1": case(lambda d: P.replace(eta_m=1.2), ParamsError, "eta_m",
                               "'eta_m'", "(0, 1]", "1.2"),
    "batched Ks with one bad element": case(
        lambda d: P.replace(Ks=np.array([1.0, -2.0, 1.5])), ParamsError, "Ks", "'Ks'",
        "-2.0", "index 1"),
    "NaN damping": case(lambda d: P.replace(Beq=float("nan")), ParamsError, "Beq", "'Beq'",
                        "must be finite"),
    "string stiffness (P19)": case(lambda d: P.replace(Ks="abc"), ParamsError, "Ks", "'Ks'",
                                   "must be a number", "'abc'"),
    # validate (files, --set) enforces the physical ranges too (A10)
    "A10 validate Ks=1e-300": case(
        lambda d: validate({**P.to_dict(), "Ks": 1e-300}, source="--set"), ParamsError, "Ks",
        "--set", "'Ks'", "1e-300", "physical range", "0.0001 .. 10000 N m/rad"),
    "A10 parameter file Ks=1e-300": case(
        lambda d: sysid.load_params(_params_file(d, json.dumps({**P.to_dict(), "Ks": 1e-300}))),
        ParamsError, "Ks", "{path}/p.json", "'Ks'", "physical range"),
    "validate bool": case(lambda d: validate({**P.to_dict(), "Kg": True}), ParamsError, "Kg",
                          "'Kg'", "must be a number"),
    # parameter files that cannot be parsed (G16b)
    "G16b 100000-deep JSON": case(lambda d: sysid.load_params(_params_file(d, "[" * 100000)),
                                  ParamsError, None, "{path}/p.json", "nested too deeply"),
    "parameter file not an object": case(lambda d: sysid.load_params(_params_file(d, "[1, 2]")),
                                         ParamsError, None, "{path}/p.json", "JSON object"),
    "parameter file not UTF-8": case(lambda d: sysid.load_params(_params_file(d, b"{\xff\xfe}")),
                                     ParamsError, None, "{path}/p.json", "UTF-8"),
    # simulate: dt as any array-like, empty input (P05, P06)
    "P05 dt=np.array(0.0)": case(lambda d: sysid.simulate(P, np.ones(20), dt=np.array(0.0)),
                                 ArgumentError, "dt", "dt must be a positive", "0.0"),
    "P05 dt=np.array(-0.002)": case(
        lambda d: sysid.simulate(P, np.ones(20), dt=np.array(-0.002)), ArgumentError, "dt",
        "dt", "-0.002"),
    "P05 dt=jnp.asarray(0.0)": case(
        lambda d: sysid.simulate(P, np.ones(20), dt=jnp.asarray(0.0)), ArgumentError, "dt",
        "dt", "0.0"),
    "P05 dt=np.array(nan)": case(
        lambda d: sysid.simulate(P, np.ones(20), dt=np.array(np.nan)), ArgumentError, "dt",
        "dt", "nan"),
    "P06 u of shape (0,)": case(lambda d: sysid.simulate(P, np.ones(0), dt=0.002),
                                ArgumentError, "u", "u must hold at least one time sample", "(0,)"),
    "P06 batch of 0 time samples": case(lambda d: sysid.simulate(P, np.ones((2, 0)), dt=0.002),
                                        ArgumentError, "u", "(2, 0)"),
    "P06 x0 of shape (3,)": case(lambda d: sysid.simulate(P, np.ones(20), dt=0.002,
                                                          x0=[0.0, 0.0, 0.0]),
                                 ArgumentError, "x0", "x0 must have shape (..., 4)"),
    "simulate method": case(lambda d: sysid.simulate(P, np.ones(20), dt=0.002, method="rk4"),
                            ArgumentError, "method", "method must be one of"),
    # frequency_response (P13)
    "P13 NaN in omega": case(lambda d: sysid.frequency_response(P, np.array([1.0, np.nan, 10.0])),
                             ArgumentError, "omega", "omega", "nan", "index 1"),
    "P13 inf in omega": case(lambda d: sysid.frequency_response(P, np.array([1.0, np.inf])),
                             ArgumentError, "omega", "omega", "inf"),
    "P13 negative omega": case(lambda d: sysid.frequency_response(P, np.array([-2.0, 1.0])),
                               ArgumentError, "omega", "omega", "-2.0", "index 0"),
    # control.grid_samples (P17, T08)
    "P17 grid eta_g 0.9 +- 50 %": case(lambda d: control.grid_samples(P, {"eta_g": 0.5}),
                                       ParamsError, "spreads", "eta_g = 0.9", "spread 0.5",
                                       "1.35", "(0, 1]"),
    "grid spread not a fraction": case(lambda d: control.grid_samples(P, {"Ks": 1.5}),
                                       ArgumentError, "spreads", "spread of Ks", "(0, 1)", "1.5"),
    "grid unknown parameter": case(lambda d: control.grid_samples(P, {"Kx": 0.2}),
                                   ArgumentError, "spreads", "unknown parameter 'Kx'"),
    "grid of all 15 parameters": case(
        lambda d: control.grid_samples(P, dict.fromkeys(sysid.params.REQUIRED_PARAMS, 0.1)),
        WorkLimitError,
        "spreads", "1.435e+07 plants", "max_plants="),
    "grid past max_plants=": case(
        lambda d: control.grid_samples(P, {"Ks": 0.2, "Jl": 0.2}, max_plants=8),
        WorkLimitError, "spreads", "9 plants", "ceiling of 8"),
    # allocation from scalar arguments is bounded before it happens
    "step_response 1e9 s": case(lambda d: analysis.step_response(P, duration=1e9, dt=1e-3),
                                WorkLimitError, "duration/dt", "1e+09 s", "state samples"),
    "step_response dt=0": case(lambda d: analysis.step_response(P, duration=1.0, dt=0.0),
                               ArgumentError, "dt", "dt must be a positive"),
    "step_reference 1e9 s": case(lambda d: control.step_reference(0.3, 1e9, 1e-3),
                                 WorkLimitError, "duration/dt", "a step reference"),
    "from_spec 1e9 samples": case(lambda d: signals.from_spec("step:1", 10**9, 1e-3),
                                  WorkLimitError, "n", "1000000000 samples"),
    "tune horizon 1e6 s (T06)": case(lambda d: control.tune(P, horizon=1e6), WorkLimitError,
                                     "horizon/dt", "tuning loop"),
    "nonlinear_departure 1e9 s": case(
        lambda d: analysis.nonlinear_departure(V, [0.1, 0.2], duration=1e9), WorkLimitError,
        "duration/dt", "2 records"),
    # ValueError raises of the modules are ArgumentErrors naming the argument
    "step_metrics settle_band": case(
        lambda d: analysis.step_metrics(np.arange(10.0), np.ones(10), settle_band=2.0),
        ArgumentError, "settle_band", "settle_band must be a fraction"),
    "closed_loop method": case(lambda d: control.closed_loop(P, np.ones(4), np.ones(5),
                                                             method="rigid"),
                              ArgumentError, "method", "method must be one of"),
    "shaper of a negative frequency": case(lambda d: shaping.zv(-1.0), ArgumentError, "wn",
                                           "wn must be a positive natural frequency"),
    # CSV rows (D12b, D12c)
    "D12b 6 cells under a 4-column header": case(
        lambda d: sysid.load_experiment(_csv_row(d, 7, _rows()[7] + ",9.5,9.5")), DataError,
        "path", "{path}/log.csv: row 8 (line 9)", "the row has 6 cells, the header row 4"),
    "D12c unquoted decimal comma": case(
        lambda d: sysid.load_experiment(_csv_row(d, 4, "0.04,0.54,0,5,0.010")), DataError,
        "path", "row 5 (line 6)", "5 cells", "a decimal comma? write 0.5 or quote the cell"),
    "D12c quoted decimal comma": case(
        lambda d: sysid.load_experiment(_csv_row(d, 4, '0.04,0.54,"0,5",0.010')), DataError,
        "path", "row 5 (line 6), column 'theta'", "'0,5' uses a decimal comma", "write 0.5"),
    "short row": case(lambda d: sysid.load_experiment(_csv_row(d, 2, "0.02,0.52")), DataError,
                      "path", "row 3 (line 4), column 'theta': no value", "2 cells"),
    # binary files (D18b, D19b, D19c)
    "D18b empty .mat": case(lambda d: sysid.load_experiment(_params_file(d, b"").rename(
        d / "log.mat")), DataError, "path", "{path}/log.mat", "not a readable MATLAB .mat"),
    "D18b empty data_vm.mat of a flexlink folder": case(
        lambda d: (d.joinpath("data_vm.mat").write_bytes(b""),
                   sysid.load_quanser_flexlink(d)), DataError, "folder", "{path}/data_vm.mat",
        "not a readable MATLAB .mat"),
    "D19b .npy under a .npz name": case(lambda d: sysid.load_experiment(_npz(d, npy=True)),
                                        DataError, "path", "{path}/log.npz", "one .npy array",
                                        "numpy.savez"),
    "D19c truncated .npz": case(lambda d: sysid.load_experiment(_npz(d, truncate=True)),
                                DataError, "path", "{path}/log.npz", "not a readable .npz"),
    # sidecars are validated when read (D21)
    "D21 params strings and null": case(
        lambda d: sysid.load_experiment(_with_sidecar(d, '{"params": {"Ks": "abc", "Jl": null}}')),
        DataError, "sidecar", "{path}/log.csv.json", "params key 'Ks'", "finite number",
        "'abc'"),
    "D21 params null": case(
        lambda d: sysid.load_experiment(_with_sidecar(d, '{"params": {"Jl": null}}')),
        DataError, "sidecar", "{path}/log.csv.json", "'Jl'", "a JSON null"),
    "sidecar params bool": case(
        lambda d: sysid.load_experiment(_with_sidecar(d, '{"params": {"Ks": true}}')),
        DataError, "sidecar", "'Ks'", "a JSON boolean"),
    "sidecar params unknown key": case(
        lambda d: sysid.load_experiment(_with_sidecar(d, '{"params": {"Kx": 1.0}}')),
        DataError, "sidecar", "'Kx'", "not a parameter name"),
    "sidecar params not an object": case(
        lambda d: sysid.load_experiment(_with_sidecar(d, '{"params": [1.0]}')),
        DataError, "sidecar", "key 'params'", "a JSON array"),
    "sidecar not an object": case(lambda d: sysid.load_experiment(_with_sidecar(d, "[]")),
                                  DataError, "sidecar", "{path}/log.csv.json", "JSON object"),
    "sidecar nested 100000 deep": case(
        lambda d: sysid.load_experiment(_with_sidecar(d, "[" * 100000)), DataError, "sidecar",
        "{path}/log.csv.json", "nested too deeply"),
    # columns (G30)
    "G30 theta=alpha": case(lambda d: sysid.load_experiment(_csv(d), columns="theta=alpha"),
                            DataError, "columns", "signals 'theta' and 'alpha'",
                            "column 'alpha'"),
    "G30 parse_columns two to one": case(lambda d: sysid.parse_columns("theta=x,alpha=x"),
                                         DataError, "columns", "'theta' and 'alpha'",
                                         "column 'x'"),
}


@pytest.mark.parametrize("name", CASES)
def test_hostile_input_is_refused(name, tmp_path):
    c = CASES[name]
    with pytest.raises(c.error) as caught:
        c.run(tmp_path)
    err = caught.value
    assert isinstance(err, sysid.SysidError)
    assert type(err) is c.error
    message = str(err)
    assert "\n" not in message
    for fragment in c.fragments:
        assert fragment.replace("{path}", str(tmp_path)) in message, message
    if c.argument is not None:
        assert err.argument == c.argument, message


def test_the_catalogue_is_large():
    assert len(CASES) >= 30


# --- positive controls -----------------------------------------------------------------------


def test_named_sets_and_model_values_lie_inside_the_ranges():
    assert set(PARAM_RANGES) == set(PARAM_NAMES)
    for name, params in NAMED_SETS.items():
        assert out_of_range(params) == {}, name
    # MODEL.md §5's other published values
    for change in ({"Beq": 4e-3}, {"Beq": 0.015}, {"Jh": 2.084e-3}, {"Jl": 5.9e-3}, {"m": 0.4}):
        assert out_of_range(P.replace(**change)) == {}
    signed = {"u0", "c2", "c3"}  # the bias and the gauge weights may take either sign
    for name, (low, high) in PARAM_RANGES.items():
        assert low < high and math.isfinite(low) and math.isfinite(high)
        assert (low < 0) == (name in signed), name
    assert PARAM_RANGES["eta_g"] == (0.0, 1.0) and PARAM_RANGES["Ks"] == (1e-4, 1e4)


def test_out_of_range_flags_but_the_laws_allow_a_suspect_set(tmp_path):
    suspect = P.replace(Ks=1e-300, Kg=2e4)  # lawful: construction accepts it
    reasons = out_of_range(suspect)
    assert set(reasons) == {"Ks", "Kg"}
    assert "below" in reasons["Ks"] and "above" in reasons["Kg"]
    path = tmp_path / "fit.json"
    sysid.save_params(suspect, path)  # any lawful set is written
    with pytest.raises(ParamsError, match="physical range"):
        sysid.load_params(path)
    assert sysid.load_params(path, ranges=False).Ks == 1e-300
    with pytest.raises(ParamsError, match="batched"):
        out_of_range(P.replace(Ks=np.array([1.0, 2.0])))


def test_edges_of_the_laws_are_accepted():
    edge = P.replace(eta_g=1.0, eta_m=1.0, Beq=0.0, Bl=0.0, Km=0.0, Kt=0.0, m=0.0, g=0.0,
                     Tc=0.0, Ks=np.float32(1e-30), Kg=70)
    assert edge.eta_g == 1.0 and edge.Kg == 70
    assert float(sysid.critical_voltage(V.replace(Kt=0.0))) == math.inf  # no torque: never
    assert validate(P.to_dict(), source="x") == P.to_dict()


def test_batched_params_simulate_and_transformations_still_construct():
    batch = P.replace(Ks=np.array([1.0, 1.25]), Jl=jnp.array([1.8e-3, 2.0e-3]))
    traj = sysid.simulate(batch, np.ones(20), dt=0.002)
    assert traj.x.shape == (2, 20, 4) and np.all(np.isfinite(np.asarray(traj.x)))

    def rate(ks, dt):  # replace with traced values, and a traced dt: not checked, no error
        check_dt(dt)
        return sysid.vector_field(P.replace(Ks=ks), jnp.array([0.0, 0.1, 0.0, 0.0]), 1.0)[2] * dt

    jitted = jax.jit(rate)(1.1, 0.002)
    mapped = jax.vmap(rate, in_axes=(0, None))(jnp.array([1.0, 1.2]), 0.002)
    slope = jax.grad(rate)(1.1, 0.002)
    assert float(jitted) == pytest.approx(float(rate(1.1, 0.002)))
    assert mapped.shape == (2,) and float(slope) == pytest.approx(0.1 / P.Jh * 0.002)
    with pytest.raises(ParamsError, match="'Ks'"):  # a concrete bad value inside jit still fails
        jax.jit(lambda x: P.replace(Ks=-1.0, Jl=x).Jl)(2e-3)
    # jax.tree.map / eqx.partition rebuild Params without construction
    dynamic, _ = eqx.partition(P, eqx.is_array)
    assert isinstance(dynamic, Params) and dynamic.Ks is None
    assert jax.tree.map(lambda v: -v, P).Ks == -P.Ks  # bypasses the check, by design


def test_files_that_are_fine_still_load(tmp_path):
    rows = _rows()
    rows.insert(5, "")  # a blank line carries no sample
    path = _csv(tmp_path, rows)
    sysid.data.sidecar_path(path).write_text('{"params": {"Ks": 1.25, "Jl": 2}, "note": "x"}')
    log = sysid.load_experiment(path)
    assert log.n == ROWS and log.metadata["sidecar"]["params"] == {"Ks": 1.25, "Jl": 2}
    npz = sysid.load_experiment(_npz(tmp_path))
    np.testing.assert_array_equal(npz.theta, log.theta)
    swapped = sysid.load_experiment(path, columns="theta=alpha,alpha=theta")
    np.testing.assert_array_equal(swapped.theta, log.alpha)


def test_huge_angles_load_without_warnings(tmp_path):
    """D15b: theta and alpha of 1e300 are finite; loading neither warns nor fails."""
    rows = [f"{DT * k:.2f},1.0,{1e300 * (1 + k / 100)!r},1e300" for k in range(ROWS)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        log = sysid.load_experiment(_csv(tmp_path, rows))
    assert log.n == ROWS and np.all(np.isfinite(log.theta))


def test_ceilings_can_be_raised_deliberately():
    with pytest.raises(WorkLimitError):
        signals.from_spec("step:1", 200, 0.01, max_samples=100)
    assert signals.from_spec("step:1", 200, 0.01, max_samples=1000).shape == (200,)
    assert control.grid_samples(P, {"Ks": 0.2, "Jl": 0.2}).Ks.shape == (9,)
    ref = control.step_reference(0.3, 0.1, 0.01)
    assert ref.shape == (11,)
