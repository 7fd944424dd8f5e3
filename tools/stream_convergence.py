#!/usr/bin/env python3
"""Convergence of the multi-process stream from 2*[±5°, ±0.5 m], seed by seed.

Runs `dstcalib run --init reference+perturb2:5,0.5 --seed S --duration D --no-exit-on-converge`
for each seed (one after the other: each run takes both cores) and prints, from the lines `run`
prints per window: the start error, the first window within 0.5° / 0.05 m of the synthetic
ground truth (stream seconds, e_r, e_t), the error at the end, the mean interval between
windows (solve time + 1 s of frames), and the frames lost or dropped by any stage.

    cargo build --release
    python3 tools/stream_convergence.py --bin target/release/dstcalib --seeds 0 1 2 3 4

`--logs DIR` keeps each run's output there (and `--parse-only` reads them back instead of
running).
"""

import argparse
import glob
import json
import os
import re
import subprocess
import sys

WINDOW = re.compile(r"window +(\d+) \[ *([\d.]+) s\] ([\w ()]+?) +frames +\d+ +e_r ([\d.]+)° +e_t ([\d.]+) m")
INITIAL = re.compile(r"initial error: e_r ([\d.]+)° +e_t ([\d.]+) m")
RUN_DIR = re.compile(r"run dir: (\S+) ")


def summarise(text, within=(0.5, 0.05)):
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)
    found = WINDOW.findall(text)
    windows = [(float(t), float(er), float(et)) for _, t, _, er, et in found]
    start = INITIAL.search(text)
    if not windows or not start:
        return None
    r0, t0 = float(start.group(1)), float(start.group(2))
    # Published as converged while worse than the start, in rotation or in translation.
    worse = sum(1 for _, _, state, er, et in found if state.startswith("converged") and (float(er) > r0 or float(et) > t0))
    first = next(((t, er, et) for t, er, et in windows if er <= within[0] and et <= within[1]), None)
    gaps = [b[0] - a[0] for a, b in zip(windows, windows[1:])]
    lost = None
    run_dir = RUN_DIR.search(text)
    # (None when the run folder is gone: `run` puts it under the temp dir.)
    paths = glob.glob(os.path.join(run_dir.group(1), "status", "*.json")) if run_dir else []
    if paths:
        lost = 0
        for path in paths:
            with open(path) as f:
                stage = json.load(f)["stage"]
            lost += stage["lost"] + stage["dropped"]
    return {
        "start": (float(start.group(1)), float(start.group(2))),
        "first": first,
        "last": windows[-1][1:],
        "windows": len(windows),
        "worse_converged": worse,
        "ends_within": windows[-1][1] <= within[0] and windows[-1][2] <= within[1],
        "interval_s": sum(gaps) / len(gaps) if gaps else float("nan"),
        "lost_or_dropped": lost,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bin", default="target/release/dstcalib")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--logs", default=None, help="keep (or, with --parse-only, read) each run's output here")
    p.add_argument("--parse-only", action="store_true")
    p.add_argument("--source", default=None, help="the stream (default: run's, synth:kitti-left,frames=60)")
    p.add_argument("--within", default="0.5,0.05", help="the target, DEG,M (default 0.5,0.05)")
    p.add_argument("extra", nargs="*", help="more arguments for `dstcalib run` (after --)")
    a = p.parse_args()
    if a.logs:
        os.makedirs(a.logs, exist_ok=True)
    within = tuple(float(v) for v in a.within.split(","))
    print(
        f"| seed | start | first within {within[0]}° / {within[1]} m | at the end | ends within | windows | interval "
        "| converged worse than start | lost+dropped |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for seed in a.seeds:
        log = os.path.join(a.logs, f"seed{seed}.txt") if a.logs else None
        if a.parse_only:
            with open(log) as f:
                text = f.read()
        else:
            print(f"running seed {seed} ({a.duration:.0f} s of stream) ...", file=sys.stderr)
            cmd = [a.bin, "run", "--init", "reference+perturb2:5,0.5", "--seed", str(seed)]
            cmd += ["--duration", str(a.duration), "--no-exit-on-converge", *a.extra]
            if a.source:
                cmd += ["--source", a.source]
            text = subprocess.run(cmd, capture_output=True, text=True).stdout
            if log:
                with open(log, "w") as f:
                    f.write(text)
        s = summarise(text, within)
        if s is None:
            print(f"| {seed} | no window lines in the output of run |")
            continue
        first = "never" if s["first"] is None else "{:.1f} s: {:.3f}° / {:.3f} m".format(*s["first"])
        print(
            f"| {seed} | {s['start'][0]:.3f}° / {s['start'][1]:.3f} m | {first} | "
            f"{s['last'][0]:.3f}° / {s['last'][1]:.3f} m | {'yes' if s['ends_within'] else 'no'} | {s['windows']} | "
            f"{s['interval_s']:.2f} s | {s['worse_converged']} | {s['lost_or_dropped']} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
