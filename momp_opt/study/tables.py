"""Text tables: Table II's layout with the measured metrics beside the paper's."""

from __future__ import annotations

from typing import Any

import numpy as np

PAPER_TABLE_II = {
    "naive": {"mean_time_s": 27.50, "frmse_m": 77.04, "frmsd_m": 77.19, "success_rate": 0.36},
    "momp": {"mean_time_s": 200.00, "frmse_m": 210.38, "frmsd_m": 214.15, "success_rate": 0.324},
    "adaptive": {"mean_time_s": 91.31, "frmse_m": 18.95, "frmsd_m": 19.32, "success_rate": 0.952},
}


LABELS = {"naive": "Naive", "momp": "MOMP", "adaptive": "Adaptive MOMP"}


def format_table(summary: dict[str, Any]) -> str:
    """Table II's layout (Time, FRMSE, FRMSD, Success) plus the extra columns, as text."""
    # the paper's labels fit 15 columns; a registered strategy's name may need more
    w = max([15, *(len(LABELS.get(n, n)) + 1 for n in summary["strategies"])])
    head = (f"{'Strategy':<{w}}{'Time [s]':>9}{'FRMSE [m]':>11}{'FRMSD [m]':>11}{'Success [%]':>13}"
            f"{'95% CI':>15}{'Declared':>10}{'Decl.prec':>10}{'Timeout':>9}{'Diverged':>9}{'med.NEES':>9}"
            f"{'NEES in band':>13}")
    lines = [head, "-" * len(head)]
    for name, m in summary["strategies"].items():
        lo, hi = m["success_ci95"]
        lines.append(
            f"{LABELS.get(name, name):<{w}}{m['mean_time_s']:>9.2f}{m['frmse_m']:>11.2f}{m['frmsd_m']:>11.2f}"
            f"{100 * m['success_rate']:>13.1f}{f'[{100 * lo:.1f}, {100 * hi:.1f}]':>15}"
            f"{100 * m['declared_rate']:>9.1f}%{_pct(m['declared_precision']):>10}"
            f"{100 * m['timeout_rate']:>8.1f}%{m['diverged']:>9d}{m['median_final_nees']:>9.2f}"
            f"{_pct(m.get('nees_in_band_fraction', float('nan'))):>13}"
        )
    lines.append("")
    lines.append("FRMSE / FRMSD without the missions ending more than 1 km off (lost): "
                 + "; ".join(f"{LABELS.get(n, n)} {m['frmse_m_excl_lost']:.1f} / {m['frmsd_m_excl_lost']:.1f} m "
                             f"({m['lost']} lost)" for n, m in summary["strategies"].items()))
    if summary.get("paired"):
        lines.append("")
        lines.append("Paired exact McNemar tests on success (same seeds):")
        for key, t in summary["paired"].items():
            a, b = key.split("_vs_")
            lines.append(f"  {LABELS.get(a, a)} vs {LABELS.get(b, b)}: only first {t['only_first']}, "
                         f"only second {t['only_second']}, p = {t['p_value']:.3g}")
    return "\n".join(lines)


def _pct(x: float) -> str:
    return "  -" if not np.isfinite(x) else f"{100 * x:.1f}%"
