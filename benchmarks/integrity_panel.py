"""One row of integrity diagrams, one per results directory, each drawn by ``momp plot study``.

Usage::

    .venv/bin/python benchmarks/integrity_panel.py --out docs/figures/integrity_estimators.png \
        results/estimators500/ekf results/estimators500/gsf results/estimators500/rbpf-1000 \
        results/estimators500/oracle-ekf

Each directory is a Monte Carlo directory (summary.json, runs.csv); its diagram is drawn into
``DIR/figures/integrity.png`` by ``momp plot study DIR --out DIR/figures`` and titled with the
directory's name in the row.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

from momp_opt.cli import main as momp  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    missing = [d for d in args.dirs if not (d / "summary.json").is_file()]
    if missing:
        print(f"integrity_panel: no summary.json in {missing[0]}", file=sys.stderr)
        return 2
    fig, axes = plt.subplots(1, len(args.dirs), figsize=(5 * len(args.dirs), 5.6), squeeze=False)
    for ax, d in zip(axes[0], args.dirs, strict=True):
        if momp(["plot", "study", str(d), "--out", str(d / "figures")]) != 0:
            return 2
        ax.imshow(mpimg.imread(d / "figures" / "integrity.png"))
        ax.set_axis_off()
        ax.set_title(d.name, fontsize=15)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
