"""Closed-loop success against training step, from `resvla eval` directories of a run's checkpoints.

    python scripts/success_curve.py --arm "ResVLA NFE 1" 'ev_resvla_*_nfe1' --arm "π0 NFE 1" 'ev_pi0_*_nfe1' \
        --plot docs/img/curve.png

Each directory's step is read from the checkpoint it evaluated (`policy_path` in its summary.json ends in
`checkpoints/<step>`); prints one markdown row per step (each arm's success, Wilson 95 % interval, episodes)
and draws the curves with their bands (resvla/common/plots.py). Episodes can differ between points (a
point extended to more episodes says so in its n).
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path


def points(pattern: str) -> list[dict]:
    out = []
    for d in sorted(glob.glob(pattern)):
        summary = Path(d) / "summary.json"
        if not summary.is_file():
            continue
        s = json.loads(summary.read_text())
        step = Path(s.get("policy_path") or "").name
        if not step.isdigit():
            sys.exit(f"{d}: its policy_path {s.get('policy_path')!r} does not end in checkpoints/<step>")
        o = s["overall"]
        out.append({"step": int(step), "success": o["rate"], "ci_low": o["ci_low"], "ci_high": o["ci_high"],
                    "n": o["n"]})
    if not out:
        sys.exit(f"no evaluation directory with a summary.json matches {pattern!r}")
    return sorted(out, key=lambda p: p["step"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arm", nargs=2, action="append", metavar=("LABEL", "GLOB"), required=True,
                    help="a label and a glob of eval directories (quote it)")
    ap.add_argument("--plot", help="write the figure here (PNG)")
    ap.add_argument("--title", default="Closed-loop success vs training step")
    args = ap.parse_args(argv)
    curves = {label: points(pattern) for label, pattern in args.arm}
    steps = sorted({p["step"] for pts in curves.values() for p in pts})
    print("| step | " + " | ".join(curves) + " |")
    print("|---:|" + "---:|" * len(curves))
    for step in steps:
        cells = []
        for pts in curves.values():
            p = next((p for p in pts if p["step"] == step), None)
            cells.append("—" if p is None else
                         f"{p['success']:.2f} [{p['ci_low']:.2f}, {p['ci_high']:.2f}] ({p['n']})")
        print(f"| {step} | " + " | ".join(cells) + " |")
    if args.plot:
        from resvla.common.plots import success_vs_step

        success_vs_step(curves, args.plot, title=args.title)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
