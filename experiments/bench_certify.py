"""Benchmark: ``sysid.certify`` of a feedback design on N drawn plants (issue 16, part 5).

The LQR design of ``quanser2010`` (20° step, 2 ms, ±10 V, 1.5 s of closed loop per plant)
on N plants drawn log-uniformly in Ks, Jl ×0.8 … ×1.2, against what a user would write
instead: a Python loop calling ``sysid.closed_loop`` and ``loop_metrics`` per plant (timed
on a subset and scaled), in the same run. Uses every device JAX sees (set
``XLA_FLAGS=--xla_force_host_platform_device_count=K`` to split the CPU).

    python experiments/bench_certify.py [--plants 100000] [--loop-plants 200] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sysid  # noqa: E402
from sysid import certify, control  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plants", type=int, default=100_000)
    parser.add_argument("--loop-plants", type=int, default=200,
                        help="plants of the per-plant loop (its time is scaled to --plants)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    nominal = sysid.load_params("quanser2010")
    gains = tuple(float(v) for v in np.asarray(control.lqr(nominal)))
    design = certify.LoopDesign(gains=gains, step_deg=20.0, dt=0.002, vmax=10.0, horizon=1.5)
    ranges = {"Ks": (0.8 * nominal.Ks, 1.2 * nominal.Ks),
              "Jl": (0.8 * nominal.Jl, 1.2 * nominal.Jl)}
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{len(jax.devices())} JAX device(s)")
    warm = certify.draw_plants(nominal, certify.BLOCK * len(jax.devices()), seed=1,
                               ranges=ranges)
    tick = time.perf_counter()
    certify.certify(design, warm)
    compile_s = time.perf_counter() - tick
    draws = certify.draw_plants(nominal, args.plants, seed=0, ranges=ranges)
    tick = time.perf_counter()
    result = certify.certify(design, draws, limits={"tip_settling_s": 0.5})
    seconds = time.perf_counter() - tick
    reference = control.step_reference(np.radians(20.0), 1.5, 0.002)
    one = nominal.replace(Ks=float(draws.Ks[0]), Jl=float(draws.Jl[0]))
    control.loop_metrics(control.closed_loop(one, gains, reference))  # compile
    tick = time.perf_counter()
    for i in range(args.loop_plants):
        one = nominal.replace(Ks=float(draws.Ks[i]), Jl=float(draws.Jl[i]))
        control.loop_metrics(control.closed_loop(one, gains, reference))
    per_plant = (time.perf_counter() - tick) / args.loop_plants
    row = {"plants": args.plants, "seconds": seconds, "first_call_seconds": compile_s,
           "plants_per_second": args.plants / seconds,
           "loop_seconds_per_plant": per_plant,
           "speedup_over_loop": per_plant * args.plants / seconds,
           "fraction_meeting": result.fraction_meeting(), "devices": result.devices}
    print(f"certify: {args.plants} closed loops of 1.5 s at 2 ms in {seconds:.1f} s "
          f"({row['plants_per_second']:.0f} plants/s; first call on one group "
          f"{compile_s:.1f} s); a Python loop of closed_loop: {1e3 * per_plant:.2f} ms per "
          f"plant, {per_plant * args.plants:.0f} s for all ({row['speedup_over_loop']:.0f}×); "
          f"{100 * result.fraction_meeting():.1f} % settle within 0.5 s")
    if args.json:
        args.json.write_text(json.dumps(row, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
