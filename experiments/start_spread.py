"""Does the answer hang on the start? The start-spread table of the real logs.

For the SRV02 link (the first half of ../shared/data/real/quanser_srv02_flexlink_leylaz2020,
the start of ``experiments/real_flexlink.py``) and the second rig's unit 6 (the README's
``sysid fit $ASEN … --stop 5`` command and start), fits each structure with ``starts=10``
(:mod:`sysid.starts`: the given start, the data's mode-frequency start, seeded starts within
×1/2 … ×2) and prints, per start, where it started, its estimates and loss (the batch's
Levenberg–Marquardt fit of that start), the loss relative to the best, and what the start
says: the best, the same optimum (every estimate within the 95 % intervals), another
optimum at a similar loss (which makes the fit suspect), or a worse optimum; then the full
fit's verdict and reasons. Skips a case whose log is absent.

    python experiments/start_spread.py [--starts 10] [--cases srv02-zoh,srv02-ode,asen6,…]

("from ×" is the start's largest factor from the given start over the free parameters.)
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import sysid  # noqa: E402
from sysid.starts import SIMILAR_LOSS, _differ  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
ASEN6 = REAL / "cu_asen2003_flexarm" / "4PM_Group37_FlexArm_Unit6.txt"


def srv02(method: str):
    """The SRV02 log's first half and real_flexlink's start."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from real_flexlink import DEFAULT_DATA, halves, starting_parameters

    if not DEFAULT_DATA.is_dir():
        return None
    first, _ = halves(sysid.load_quanser_flexlink(DEFAULT_DATA))
    free = ("Ks", "Jl", "Km", "Kt") + (("Tc",) if method == "ode" else ())
    return first, starting_parameters(), free, method


def asen6():
    """The README's second-rig command: unit 6, the first 5 s at 2 ms, its --set start."""
    if not ASEN6.is_file():
        return None
    record = sysid.load_experiment(ASEN6, columns="t=1,u=7,theta=2,alpha=3", time_unit="ms",
                                   scale={"alpha": -2.2222}, stop=5.0, resample=0.002)
    start = sysid.load_params("quanser2010").replace(
        Jh=0.002, Kg=48.4, Rm=3.29, Km=0.0107, Kt=0.0107, Jl=0.0142, Ks=1.82, m=0.001)
    return record, start, sysid.DEFAULT_FREE, "zoh"


def asen6_friction():
    """Unit 6's first 5 s with experiments/second_rig.py's loader and start (the lab's
    constants, Bl for 2 % damping, Tc 0.02 N m), its friction candidate's free set."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from second_rig import load_station, rig_start

    if not ASEN6.is_file():
        return None
    start = rig_start()
    record, _ = load_station(ASEN6, start)
    return (sysid.data.crop(record, None, 5.0), start,
            ("Ks", "Jl", "Km", "Kt", "Tc", "Beq", "Bl"), "ode")


CASES = {"srv02-zoh": lambda: srv02("zoh"), "srv02-ode": lambda: srv02("ode"),
         "asen6": asen6, "asen6-friction": asen6_friction}


def table(result: sysid.FitResult) -> str:
    """One row per start (module docstring)."""
    spread = result.start_spread
    head = (f"{'start':>5}  {'origin':<44}{'from ×':>8}" + "".join(f"{n:>11}" for n in spread.free)
            + f"{'loss':>12}{'Δloss %':>9}  says")
    lines = [head]
    for k in range(len(spread.losses)):
        rel = spread.relative_loss(k)
        if k == spread.best:
            says = "best"
        elif k in spread.distinct:
            says = "OTHER OPTIMUM, similar loss (suspect)"
        elif rel < SIMILAR_LOSS and not any(_differ(spread, k, spread.best, i)
                                            for i in range(len(spread.free))):
            says = "same optimum"
        elif rel < SIMILAR_LOSS:
            says = "same loss, estimates differ"
        elif rel == float("inf"):
            says = "failed to simulate"
        else:
            says = "worse optimum"
        says += "" if spread.converged[k] else " (not converged)"
        factor = max(math.exp(abs(math.log(a / b))) if a > 0 and b > 0 else 1.0
                     for a, b in zip(spread.starts[k], spread.starts[0], strict=True))
        lines.append(f"{k + 1:>5}  {spread.origins[k][:44]:<44}{factor:>8.3g}"
                     + "".join(f"{v:>11.4g}" for v in spread.estimates[k])
                     + f"{spread.losses[k]:>12.6g}{100 * rel:>9.3g}  {says}")
    lines.append(f"final fit (from start {spread.continued_from + 1}): verdict "
                 f"{result.verdict}; FIT {sysid.cli._common.fit_cells(result.fit_percent[0])}")
    lines.extend(f"  suspect: {reason}" for reason in result.suspect_reasons)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--starts", type=int, default=10)
    parser.add_argument("--cases", default=",".join(CASES))
    args = parser.parse_args(argv)
    import sysid.cli._common  # noqa: F401  (fit_cells)

    for name in args.cases.split(","):
        case = CASES[name]()
        if case is None:
            print(f"== {name}: skipped (log absent)")
            continue
        record, start, free, method = case
        tick = time.perf_counter()
        result = sysid.fit(record, start, free=free, method=method, starts=args.starts)
        print(f"\n== {name}: {', '.join(free)} ({method}), {len(record.t)} samples, "
              f"{args.starts} starts, {time.perf_counter() - tick:.0f} s")
        print(table(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
