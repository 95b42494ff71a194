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
    """Table II's layout (Time, FRMSE, FRMSD, Success) plus the extra columns, as text.

    Then a second table (at most 120 columns for the paper's labels) with both success definitions —
    Table II's (within d at the end, whatever the status) and Section V's (declared and within d) —
    with their Wilson intervals, the declared precision's one-sided 95 % Clopper-Pearson lower bound
    and the median certified radius d* at the end, over all missions and over the timeouts.
    """
    # the paper's labels fit 15 columns; a registered strategy's name may need more
    w = max([15, *(len(LABELS.get(n, n)) + 1 for n in summary["strategies"])])
    head = (f"{'Strategy':<{w}}{'Time [s]':>9}{'FRMSE [m]':>11}{'FRMSD [m]':>11}{'Success [%]':>13}"
            f"{'95% CI':>15}{'Declared':>10}{'Decl.prec':>10}{'Timeout':>9}{'Diverged':>9}{'med.NEES':>9}"
            f"{'NEES in band':>13}")
    lines = [head, "-" * len(head)]
    for name, m in summary["strategies"].items():
        lo, hi = m["success_ci95"]
        lines.append(
            f"{LABELS.get(name, name):<{w}}{_metres(m['mean_time_s']):>9}{_metres(m['frmse_m']):>11}"
            f"{_metres(m['frmsd_m']):>11}{_pct_plain(m['success_rate']):>13}{_interval([lo, hi]):>15}"
            f"{_pct(m['declared_rate']):>10}{_pct(m['declared_precision']):>10}"
            f"{_pct(m['timeout_rate']):>9}{m['diverged']:>9d}{_metres(m['median_final_nees']):>9}"
            f"{_pct(m.get('nees_in_band_fraction', float('nan'))):>13}"
        )
    lines.append("")
    failed = {n: m for n, m in summary["strategies"].items() if m.get("errors")}
    if failed:
        lines.append("Missions that raised (rows with status 'error' and their traceback; the metrics above leave "
                     "them out): " + "; ".join(f"{LABELS.get(n, n)} {m['errors']} of {m['runs']}"
                                                + (f" ({m['first_error']})" if m.get("first_error") else "")
                                                for n, m in failed.items()))
    lines.append("FRMSE / FRMSD without the missions ending more than 1 km off (lost): "
                 + "; ".join(f"{LABELS.get(n, n)} {_one(m['frmse_m_excl_lost'])} / {_one(m['frmsd_m_excl_lost'])} m "
                             f"({m['lost']} lost)" for n, m in summary["strategies"].items()))
    if any(not np.isfinite(m.get("nees_in_band_fraction", float("nan"))) for m in summary["strategies"].values()):
        lines.append("NEES in band: the share of time steps whose NEES averaged over the missions lies in its 95 % "
                     "chi-square band; - where fewer than 10 missions were flying at every step.")
    lines.append("")
    lines += _success_table(summary, w)
    if summary.get("paired"):
        lines.append("")
        lines.append("Paired exact McNemar tests on success (same seeds):")
        for key, t in summary["paired"].items():
            a, b = key.split("_vs_")
            pairs = sum(t.get(k, 0) for k in ("both", "neither", "only_first", "only_second"))
            if pairs == 0 and "both" in t:  # every seed of one of them raised: nothing to test
                lines.append(f"  {LABELS.get(a, a)} vs {LABELS.get(b, b)}: no seed where both flew to the end")
                continue
            lines.append(f"  {LABELS.get(a, a)} vs {LABELS.get(b, b)}: only first {t['only_first']}, "
                         f"only second {t['only_second']}, p = {t['p_value']:.3g}")
    return "\n".join(lines)


def _success_table(summary: dict[str, Any], w: int) -> list[str]:
    """Both success definitions, the declared precision's lower bound and the certified radius, as lines."""
    nan = float("nan")
    head = (f"{'Strategy':<{w}}{'Within d [%]':>13}{'95% CI':>15}{'Decl.+within [%]':>18}{'95% CI':>15}"
            f"{'Prec. >=':>11}{'med. d* [m]':>13}{'d* timeouts [m]':>17}")
    lines = [head, "-" * len(head)]
    for name, m in summary["strategies"].items():
        lines.append(
            f"{LABELS.get(name, name):<{w}}{_pct_plain(m.get('success_rate', nan)):>13}"
            f"{_interval(m.get('success_ci95')):>15}{_pct_plain(m.get('declared_success_rate', nan)):>18}"
            f"{_interval(m.get('declared_success_ci95')):>15}{_pct(m.get('declared_precision_lower95', nan)):>11}"
            f"{_metres(m.get('median_certified_radius_m', nan)):>13}"
            f"{_metres(m.get('median_certified_radius_timeout_m', nan)):>17}"
        )
    lines += [
        "Within d: true final position within d, whatever the status (Table II's success). Decl.+within: declared",
        "complete and truly within d (Section V; a timeout or a divergence fails). Prec. >=: one-sided 95 %",
        "Clopper-Pearson lower bound of the declared precision. d*: the smallest d the final belief certifies at",
        "1 - alpha by (42), median over the missions (diverged left out) and over the timeouts.",
    ]
    if any("d_star_coverage" in m for m in summary["strategies"].values()):
        lines.append("d* covers the truth [%] (missions truly within their final d*; an honest belief: >= 1 - alpha), "
                     "95 % Wilson interval:")
        lines += [f"  {LABELS.get(n, n):<{w}}{_pct_plain(m.get('d_star_coverage')):>6} "
                  f"{_interval(m.get('d_star_coverage_ci95'))}; at the timeouts (d* is what the user reads there) "
                  f"{_pct_plain(m.get('d_star_coverage_timeout'))} {_interval(m.get('d_star_coverage_timeout_ci95'))}"
                  for n, m in summary["strategies"].items()]
    return lines


def _pct_plain(x: float | None) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def _interval(ci: Any) -> str:
    try:
        lo, hi = (float(v) for v in ci)
    except (TypeError, ValueError):
        return "-"
    return "-" if not (np.isfinite(lo) and np.isfinite(hi)) else f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def _metres(x: float | None) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.2f}"


def _pct(x: float | None) -> str:
    return "  -" if x is None or not np.isfinite(x) else f"{100 * x:.1f}%"


def _one(x: float | None) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.1f}"
