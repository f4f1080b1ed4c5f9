"""Benchmark: the wall time of a ``sysid`` command in a fresh process, with and without the
persistent compilation cache (issue 16, part 1).

Each command runs three times, each time as a new process: into an empty cache (it compiles
and fills the cache), again (it loads the kernels), and with ``--no-cache``. It also times
``python -c "import jax"`` and ``import sysid.cli``, the part of a command no cache can
save. The cache is a temporary folder (``SYSID_CACHE_DIR``), removed afterwards.

    python experiments/bench_cli.py [--repeats 3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = {
    "fit": ["fit", str(ROOT / "data" / "quanser2010_prbs.csv"), "--init", "quanser2010",
            "--set", "Ks=0.8,Jl=0.0025", "--out", "{out}"],
    "simulate": ["simulate", "--params", "quanser2010", "--input", "prbs:1", "--duration", "8",
                 "--dt", "0.002", "--out", "{out}.csv"],
    "tune": ["tune", "--params", "quanser2010", "--json", "{out}.json"],
    "shape": ["shape", "--params", "quanser2010", "--kind", "robust", "--band", "0.2",
              "--json", "{out}.json"],
}


def _environment(cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env["SYSID_CACHE_DIR"] = str(cache)
    env.pop("SYSID_NO_CACHE", None)
    return env


def _timed(argv: list[str], env: dict[str, str], cwd: Path) -> float:
    tick = time.perf_counter()
    done = subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, timeout=900)
    seconds = time.perf_counter() - tick
    if done.returncode not in (0, 3):
        raise RuntimeError(f"{' '.join(argv)} failed:\n{done.stderr[-2000:]}")
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs of each kind; the best is reported (default 3)")
    parser.add_argument("--commands", default=",".join(COMMANDS))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    python = sys.executable
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"python {platform.python_version()}")
    rows = {}
    with tempfile.TemporaryDirectory(prefix="sysid-bench-cli-") as folder:
        work = Path(folder)
        env = _environment(work / "cache")
        rows["import jax"] = {"warm": min(_timed([python, "-c", "import jax"], env, work)
                                          for _ in range(args.repeats))}
        rows["import sysid.cli"] = {"warm": min(
            _timed([python, "-c", "import jax; import sysid.cli"], env, work)
            for _ in range(args.repeats))}
        for name in args.commands.split(","):
            times = {"first": [], "second": [], "no cache": []}
            for repeat in range(args.repeats):
                shutil.rmtree(work / "cache", ignore_errors=True)
                for kind in times:
                    out = work / f"{name}-{repeat}-{kind.replace(' ', '-')}"
                    command = [python, "-m", "sysid.cli"] + [
                        part.format(out=out) for part in COMMANDS[name]]
                    if kind == "no cache":
                        command.append("--no-cache")
                    times[kind].append(_timed(command, env, work))
            rows[name] = {kind: min(values) for kind, values in times.items()}
            row = rows[name]
            print(f"sysid {name:<9} first {row['first']:6.2f} s  second {row['second']:6.2f} s "
                  f"({100 * row['second'] / row['first']:.0f} % of the first)  no cache "
                  f"{row['no cache']:6.2f} s", flush=True)
    print(f"import jax {rows['import jax']['warm']:.2f} s; import jax + sysid.cli "
          f"{rows['import sysid.cli']['warm']:.2f} s (python -c, best of {args.repeats})")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
