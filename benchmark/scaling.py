"""A scaling run's summary: wall time and peak memory against the number of images, per method.

`ace0-benchmark --sizes 90 180 ...` benchmarks each scene at those image counts (subsets
`<scene>@<count>`, `scenes.subset_scene`), every method in its own process with its peak memory
measured. This module collects those entries by scene and method and fits the log-log slope of
time and of memory against the image count (1 = linear, 2 = quadratic); `benchmark.report`
draws and tabulates them.
"""

from __future__ import annotations

import math

import numpy as np

GIB = float(1 << 30)


def scaling_rows(results: dict) -> dict[str, dict[str, list[dict]]]:
    """Scene -> method -> one row per size (ascending): n, status, seconds, peak_rss_gib and accuracy."""
    table: dict[str, dict[str, list[dict]]] = {}
    for scene in results["scenes"].values():
        base = scene.get("subset_of")
        if base is None:
            continue
        for method, entry in scene["methods"].items():
            if entry["status"] == "not_run":
                continue
            poses = entry.get("poses") or {}
            peak = entry.get("peak_rss_bytes") or (entry.get("details") or {}).get("peak_rss_bytes")
            table.setdefault(base, {}).setdefault(method, []).append(
                {
                    "n": scene["num_images"],
                    "status": entry["status"],
                    "seconds": entry.get("seconds"),
                    "peak_rss_gib": None if not peak else peak / GIB,
                    "registered": entry.get("num_posed"),
                    "registration_rate": poses.get("registration_rate"),
                    "share_5cm_5deg": poses.get("share_5cm_5deg"),
                    "share_5deg_5pct": poses.get("share_5deg_5pct"),
                    "median_rotation_deg": poses.get("median_rotation_deg"),
                    "median_centre_error": poses.get("median_centre_error"),
                    "median_centre_error_abs": poses.get("median_centre_error_abs"),
                }
            )
    for methods in table.values():
        for rows in methods.values():
            rows.sort(key=lambda row: row["n"])
    return table


def loglog_slope(counts, values) -> float | None:
    """Least-squares slope of log(value) against log(count) over the finite positive pairs; None below two."""
    pairs = [(n, v) for n, v in zip(counts, values) if v is not None and math.isfinite(v) and v > 0 and n > 0]
    if len({n for n, _ in pairs}) < 2:
        return None
    x, y = np.log([n for n, _ in pairs]), np.log([v for _, v in pairs])
    return float(np.polyfit(x, y, 1)[0])


def slopes(rows: list[dict], key: str) -> tuple[float | None, float | None]:
    """(slope over every finished size, slope without the smallest size) of `key` against n."""
    done = [row for row in rows if row["status"] == "ok"]
    counts, values = [row["n"] for row in done], [row[key] for row in done]
    return loglog_slope(counts, values), loglog_slope(counts[1:], values[1:])


def summary(results: dict) -> dict:
    """results.json's "scaling" part: rows and slopes per scene and method."""
    out = {}
    for scene, methods in scaling_rows(results).items():
        out[scene] = {}
        for method, rows in methods.items():
            time_all, time_tail = slopes(rows, "seconds")
            memory_all, memory_tail = slopes(rows, "peak_rss_gib")
            out[scene][method] = {
                "rows": rows,
                "time_slope": time_all,
                "time_slope_without_smallest": time_tail,
                "memory_slope": memory_all,
                "memory_slope_without_smallest": memory_tail,
            }
    return out
