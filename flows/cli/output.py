"""What a verb gives back: text tables, one JSON object, exit codes.

Every verb prints through here (`flows.cli.*`); library code returns dicts and prints nothing.
"""

from __future__ import annotations

import json
from typing import Any

EXIT_BAD_INPUT = 2
EXIT_AUDIT_FAILED = 3


def print_json(obj: Any) -> None:
    print(json.dumps(obj, default=_json_default, allow_nan=False))


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def print_flatness(summary: dict[str, Any]) -> None:
    n = summary["normal"]
    print(f"points               {summary['n_points']}")
    print(
        f"flatness (exact MZ)  {summary['flatness_mm']:.6f} mm   normal ({n[0]:+.6f}, {n[1]:+.6f}, {n[2]:+.6f})"
    )
    print(f"flatness (LSQ P-V)   {summary['lsq_flatness_mm']:.6f} mm")
    if summary.get("flatness_u_mm") is not None:
        lo, hi = summary["flatness_ci95_mm"]
        est = summary.get("flatness_estimate_mm", summary["flatness_corrected_mm"])
        print(
            f"estimate (bias-corr) {est:.6f} mm   95 % [{lo:.6f}, {hi:.6f}] mm"
            f" (U -{est - lo:.6f} / +{hi - est:.6f})   u {summary['flatness_u_mm']:.6f} mm"
            f"   noise bias {summary['flatness_bias_mm']:+.6f} mm"
        )
    if summary.get("verdict") is not None:
        print(
            f"verdict              {summary['verdict']}  ({summary.get('decision_rule')},"
            f" tolerance {summary.get('tolerance_mm')} mm): {summary.get('verdict_reason', '')}"
        )
    if summary.get("de_pso_flatness_mm") is not None:
        print(
            f"flatness (DE-PSO)    {summary['de_pso_flatness_mm']:.6f} mm   gap to exact "
            f"{summary['de_pso_flatness_mm'] - summary['flatness_mm']:+.2e} mm"
        )
    print(
        f"deviations           max {summary['max_dev_mm']:+.6f}  min {summary['min_dev_mm']:+.6f}  "
        f"rms {summary['rms_mm']:.6f} mm"
    )
    if summary.get("lp_agrees") is not None:  # None: the method ran no LP cross-check
        print(
            f"LP cross-check       {'agrees' if summary['lp_agrees'] else 'DISAGREES'} "
            f"({summary['lp_disagreement_mm']:.1e} mm)"
        )
    for label, sub in (summary.get("per_panel") or {}).items():
        print(f"  panel {label:<12} {sub['flatness_mm']:.6f} mm  ({sub['n_points']} points)")
    if summary.get("run_id"):
        print(f"run                  {summary['run_id']}  ({summary['run_dir']})")


def _fmt(v: Any, spec: str = ".4f") -> str:
    return "-" if v is None else format(v, spec)


def print_repeatability(out: dict[str, Any]) -> None:
    free = out.get("alignment") == "similarity"
    unit = "relative units (scale unknown: lengths in the first run's)" if free else "mm"
    print(f"Flatness detection repetition (paper Table 2 layout), {unit}")
    print(f"{'run':<28} {'flatness':>9} {'largest dev':>12} {'smallest dev':>13} {'u':>8}")
    for r in out["runs"]:
        print(
            f"{r['run_id']:<28} {r['flatness_mm']:9.4f} {_fmt(r['max_dev_mm'], '+12.4f')}"
            f" {_fmt(r['min_dev_mm'], '+13.4f')} {_fmt(r['flatness_u_mm'], '8.4f')}"
        )
    sx, sy, sz = out["coord_std_mm"]
    print(
        f"flatness std {out['flatness_std_mm']:.4f}  range {out['flatness_range_mm']:.4f};"
        f" {out['n_common_targets']} common targets, coordinate std (RMS over targets)"
        f" x {sx:.4f} y {sy:.4f} z {sz:.4f}"
    )
    if out.get("alignment") == "similarity":
        rms = "; ".join(" / ".join(f"{v:.4f}" for v in row) for row in out["rms_to_first_mm"])
        print(
            f"alignment: similarity (7 parameters; {out['units']}); scales onto the first run "
            f"{', '.join(f'{v:.6f}' for v in out['scales'])}; RMS x/y/z to the first run {rms}"
        )


def print_reference(out: dict[str, Any]) -> None:
    print("Flatness detection compared with a reference (paper Tables 3-4 layout), mm")
    print(f"{'detection':<12} {'flatness':>9} {'largest dev':>12} {'smallest dev':>13}")
    for r in out["rows"]:
        print(
            f"{r['detection']:<12} {r['flatness_mm']:9.4f} {r['max_dev_mm']:+12.4f}"
            f" {r['min_dev_mm']:+13.4f}"
        )
    print(
        f"difference {out['difference_mm']:+.4f} mm, combined u {_fmt(out['difference_u_mm'])}"
        f" mm (En {_fmt(out['en'], '.2f')}); {out['n_common']} common targets; RMSE after "
        + (
            "rigid fit"
            if out.get("alignment", "rigid") == "rigid"
            else f"similarity fit (scale {out['scale']:.6f}: the run's scale is unknown)"
        )
        + f" x {out['rmse_mm'][0]:.4f} y {out['rmse_mm'][1]:.4f} z {out['rmse_mm'][2]:.4f}"
    )
