"""`tether eval`'s table: one row per cell (`evaluate.Cell.summary`), the columns
docs/evaluation.md describes; the JSON after it carries the same numbers per cell and per
episode. Also the rates' 95 % interval (`wilson_interval`), which `bench closed-loop` shares."""

from __future__ import annotations

import math


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval for a binomial proportion (well-behaved at 0/n and n/n)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes {successes} not in [0, {n}]")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # At 0/n and n/n the bound is exactly 0 or 1 (rounding would leave 1e-16 off).
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def format_table(cells) -> str:
    """Cells (`evaluate.Cell`) as an aligned text table, one row each."""
    rows = [("task", "wording", "n", "success", "rate", "95% CI", "t_success (median)",
             "lifted", "closest (median)", "1st close: on / nearest named / closed",
             "1st close miss: along / |across| (median)", "yaw off faces (median)",
             "speed at 1st close (median)", "regrasped (succeeded)", "lifted by arm",
             "chunks/ep", "delay p50 (steps)", "stale", "viol", "other CPU (max)")]
    sums = [c.summary() for c in cells]
    for s in sums:
        t = s["time_to_success_s_median"]
        d = s["min_target_distance_m_median"]
        v = s["first_close_speed_m_s_median"]
        al, ac = s["first_close_along_m_median"], s["first_close_across_abs_m_median"]
        yo = s["first_close_yaw_off_deg_median"]
        rows.append((s["task"], s["wording"], str(s["episodes"]), str(s["successes"]),
                     f"{s['rate']:.2f}", f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]",
                     "-" if t is None else f"{t:.1f} s", str(s["lifted"]),
                     "-" if d is None else f"{100 * d:.1f} cm",
                     f"{s['first_close_on_named']} / {s['first_close_nearest_named']} / "
                     f"{s['closed']}",
                     "-" if al is None else f"{100 * al:+.1f} / {100 * ac:.1f} cm",
                     "-" if yo is None else f"{yo:.0f} deg",
                     "-" if v is None else f"{100 * v:.1f} cm/s",
                     f"{s['regrasped']} ({s['regrasped_successes']})",
                     ", ".join(f"{a}: {k}" for a, k in s["lifted_by_arm"].items()) or "-",
                     "-" if s["chunks_received_mean"] is None else f"{s['chunks_received_mean']:.1f}",
                     "-" if s["measured_delay_steps_median"] is None
                     else f"{s['measured_delay_steps_median']:g}",
                     str(s["stale_chunks"]), str(s["limit_violations"]),
                     "-" if s["other_cpu_cores_max"] is None
                     else f"{s['other_cpu_cores_max']:.2f}"))
    if any(s["served_target_error_m_median"] is not None for s in sums):
        rows[0] += ("served target error / along (median)", "served yaw error (median)")
        for i, s in enumerate(sums, 1):
            e, a = s["served_target_error_m_median"], s["served_target_along_m_median"]
            y = s["served_target_yaw_deg_median"]
            rows[i] += ("-" if e is None else
                        f"{100 * e:.1f} / {'-' if a is None else f'{100 * a:+.1f}'} cm",
                        "-" if y is None else f"{y:.0f} deg")
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(v.ljust(w[i]) for i, v in enumerate(r)) for r in rows)
