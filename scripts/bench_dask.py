"""Passes on a local Dask cluster against one process, on this machine.

Renders ``scenes/default.xml`` (spot, --resolution 480x360) at --spp samples in --passes passes with
``sphere-patch render`` three ways, each a fresh command timed from start to exit (Python
start-up, scene loads, cluster start and kernel loading from Dr.Jit's cache on disk
included):

1. ``plain``: the passes in the command's own process (Dr.Jit: one thread per core);
2. ``--workers 1``: one Dask worker process (Dr.Jit: one thread per core);
3. ``--workers 2``: two worker processes (Dr.Jit: cores // 2 threads each).

A first round of all three, not counted, fills Dr.Jit's kernel cache; then --repeat rounds,
the configurations interleaved so that a change in the machine's load hits them alike.
Reported: each run's wall time, the time of its passes (the time the command prints for them)
and the CPU time of its processes, their medians, the ratios of the medians, and the
machine's load average before the runs (others' work on a shared machine stretches the wall
times; the CPU times show the work each way takes). Not a test: run it by hand.

    .venv/bin/python scripts/bench_dask.py [--spp 256] [--repeat 3] [--out docs/bench/bench_dask.txt]

Prints each run as it ends, then the table, which it also writes to --out. A quick run:
``--spp 1 --passes 2 --repeat 1 --resolution 16x12 --out /tmp/bench_dask.txt``.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "scenes", "default.xml")
CONFIGS = {"plain": [], "--workers 1": ["--workers", "1"], "--workers 2": ["--workers", "2"]}


def cpu_seconds():
    """User + system CPU seconds of this process's finished children and their children
    (the workers of a local cluster are the command's children, reaped before it exits)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(extra, spp, passes, resolution, out):
    """One ``sphere-patch render`` command: (wall seconds, seconds of its passes, CPU
    seconds of its processes)."""
    cmd = [sys.executable, "-m", "sphere_patch.cli", "render", SCENE, "-o", out, "--spp",
           str(spp), "--passes", str(passes), "--resolution", resolution, "--fresh"] + extra
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}")
    m = re.search(r"rendered now\) in ([0-9.]+) s", r.stdout)
    return wall, float(m.group(1)), cpu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--passes", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3, help="counted rounds (at least 1)")
    ap.add_argument("--resolution", default="480x360")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "bench", "bench_dask.txt"),
                    help="where the table goes (default: %(default)s)")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat: at least 1")
    import distributed
    import drjit
    import mitsuba

    cores = len(os.sched_getaffinity(0))
    times = {name: [] for name in CONFIGS}
    loads = []     # the machine's 1-minute load average before each counted run
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(args.repeat + 1):
            for name, extra in CONFIGS.items():
                load = os.getloadavg()[0]
                wall, passes, cpu = run(extra, args.spp, args.passes, args.resolution,
                                        os.path.join(tmp, "b.exr"))
                print(f"round {rnd}{' (warm-up, not counted)' if rnd == 0 else ''}: {name:<12} "
                      f"{wall:6.2f} s wall, {passes:6.2f} s passes, {cpu:6.2f} CPU s (load "
                      f"average before: {load:.2f})", flush=True)
                if rnd:
                    times[name].append((wall, passes, cpu))
                    loads.append(load)
    med = {n: [statistics.median(x[i] for x in t) for i in range(3)] for n, t in times.items()}
    lines = [f"scenes/default.xml, {args.resolution}, {args.spp} spp in {args.passes} passes, "
             f"{cores} cores; drjit {drjit.__version__}, mitsuba {mitsuba.__version__}, "
             f"distributed {distributed.__version__}; {args.repeat} rounds after a warm-up; "
             f"1-minute load average before the counted runs {min(loads):.2f} to "
             f"{max(loads):.2f} (the machine is shared)",
             "command: .venv/bin/python scripts/bench_dask.py " + " ".join(argv or sys.argv[1:]),
             "| run | wall s (each round) | passes s (each round) | CPU s (each round) "
             "| wall s, median | passes s, median | CPU s, median |",
             "|---|---|---|---|---|---|---|"]
    for n, t in times.items():
        each = [", ".join(f"{x[i]:.1f}" for x in t) for i in range(3)]
        lines.append(f"| {n} | {' | '.join(each)} | "
                     + " | ".join(f"{m:.1f}" for m in med[n]) + " |")
    lines.append("")
    for a, b in (("--workers 2", "--workers 1"), ("--workers 2", "plain"), ("--workers 1", "plain")):
        lines.append(f"{a} / {b}: wall {med[a][0] / med[b][0]:.2f}, passes "
                     f"{med[a][1] / med[b][1]:.2f}, CPU {med[a][2] / med[b][2]:.2f}")
    text = "\n".join(lines) + "\n"
    print(text)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
