"""bench.md: the suite's results as markdown tables."""

from __future__ import annotations


def _second_half(r: dict) -> str:
    """A repeated node case's rates over each run's second half (bench/node.py ``repeated``), when it has them."""
    late = r.get("processed_rate_2nd_half_hz_runs")
    if late is None:
        return ""
    rates = ", ".join(f"{x:.1f}" for x in late)
    return f" (second half of each run: {rates} Hz, {r['runs_at_target_hz_2nd_half']} of {r['runs']})"


def to_markdown(results: dict) -> str:
    m = results["machine"]
    lines = [
        f"Machine: {m['processor']}, {m['cpus']} CPUs, torch {m['torch']} ({m['torch_threads']} threads), "
        f"GPU: {m['cuda'] or 'none'}",
        "",
        "| Benchmark | Case | p50 [ms] | p95 [ms] | n |",
        "|---|---|---|---|---|",
    ]
    for bench, cases in results["results"].items():
        if bench == "soak":
            continue
        for case, r in cases.items():
            if "p50_ms" in r:  # the tracking rows have their own table
                lines.append(f"| {bench} | {case} | {r['p50_ms']:.3f} | {r['p95_ms']:.3f} | {r['n']} |")
    tracking = results["results"].get("tracking", {})
    if tracking:
        lines += [
            "",
            "| Tracking case | split | frames (tracked) | tracks | tracks lost (re-detections deferred) "
            "| frame p50 [ms] | jitter p50 [mm, deg] (of the error: the camera's motion taken out) "
            "| flips | other turns > 30 deg | id changes | ADD(-S) right | mean ADD(-S) recall "
            "| instances steady (id changes) | tracked frame p50 [ms]: decode, region, ICP, checks, all tracks |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        nan = float("nan")
        for case, r in tracking.items():
            recall = r.get("add_s_recall_mean")
            st = r.get("tracked_stage_ms_p50") or {}
            keys = ("decode", "track_region", "track_icp", "track_checks", "track")
            stages = ", ".join(f"{st[k]:.1f}" for k in keys) if all(k in st for k in keys) else "-"
            steady = (
                f"{r['instances_steady']} of {r['instances_in_view']} ({r['instance_id_changes']})"
                if "instances_in_view" in r
                else "-"
            )
            lines.append(
                f"| {case} | {r.get('split', 'tuning')} | {r['frames']} ({r['frames_tracked']}) | "
                f"{r.get('tracks_p50', 0):.0f} | {r['tracks_lost']} ({r.get('redetections_deferred', '-')}) | "
                f"{r['frame_ms']['p50_ms']:.1f} | {r['jitter_mm_p50']:.2f}, {r['jitter_deg_p50']:.2f} "
                f"({r.get('error_jitter_mm_p50', nan):.2f}, {r.get('error_jitter_deg_p50', nan):.2f}) | "
                f"{r['flips']} | "
                f"{r.get('pose_switches', '-')} | {r['id_changes']} | "
                f"{100 * r['add_s_right_fraction']:.1f}% of {r['followed_poses']} | "
                + (f"{100 * recall:.1f}% |" if recall is not None else "- |")
                + f" {steady} | {stages} |"
            )
        extra = tracking.get("table12_track", {}).get("ms_per_extra_track")
        if extra is not None:
            lines.append(f"\nTracked frame, cost per extra track (table8 -> table12, track): {extra:.1f} ms")
    sizes = results["results"].get("frame_sizes", {})
    if sizes:
        lines += [
            "",
            "| Frame | bound | p50 [ms] | peak RSS [MB] | RSS after load [MB] | working scale |",
            "|---|---|---|---|---|---|",
        ]
        for case, r in sizes.items():
            peak = f"> {r['peak_rss_mb']:.0f} (stopped)" if r.get("over") else f"{r['peak_rss_mb']:.0f}"
            lens = ", wide-lens K" if r.get("keep_focal") else ""
            bound = "none" if case.endswith("unbounded") else "defaults"
            lines.append(
                f"| {r['width']}x{r['height']}{lens} | {bound} | "
                f"{r['p50_ms']:.0f} | {peak} | {r.get('rss_after_load_mb', float('nan')):.0f} | "
                f"{r.get('working_scale', float('nan')):.2f} |"
            )
    large = results["results"].get("large_frame", {})
    if large:
        lines += [
            "",
            "| Large frame, then a good one 50 ms later | good frame answered p50 [ms] | max [ms] | "
            "large frame answered | its answer p50 [ms] |",
            "|---|---|---|---|---|",
        ]
        for case, r in large.items():
            own = "-" if r["large_frame_p50_ms"] is None else f"{r['large_frame_p50_ms']:.0f}"
            lines.append(
                f"| {case} | {r['p50_ms']:.0f} | {r['max_ms']:.0f} | {r['large_frame_answered']} of {r['n']} | {own} |"
            )
    for r in results["results"].get("soak", {}).values():
        from ..soak import to_markdown as soak_markdown

        lines += ["", soak_markdown(r).rstrip()]
    node = results["results"].get("node", {})
    if node:
        lines += [
            "",
            "| Node run | published | processed | processed rate [Hz] | poses / frame | "
            "node inference p50 [ms] | node ROS overhead p50 [ms] | checkpoint |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for case, r in node.items():
            fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
            lines.append(
                f"| {case} | {r['published_frames']} | {r['processed_frames']} | "
                f"{fmt(r['processed_rate_hz'])} | {r['poses_per_frame']:.1f} | "
                f"{fmt(r['node_inference_p50_ms'])} | {fmt(r['node_ros_overhead_p50_ms'])} | "
                f"{r['checkpoint']} |"
            )
        for case, r in node.items():
            if r.get("runs", 1) > 1:
                jumps, ids = r.get("flips_runs", "-"), r.get("instance_id_changes_runs", "-")
                lines.append(
                    f"\n{case}, {r['runs']} runs (the row above: the median one): processed rate "
                    f"{', '.join(f'{x:.1f}' for x in r['processed_rate_hz_runs'])} Hz, {r['runs_at_target_hz']} of "
                    f"{r['runs']} at >= {r['target_hz']:g} Hz{_second_half(r)}; instances steady "
                    f"{r.get('instances_steady_runs', '-')}, "
                    f"rotation jumps {jumps}, id changes {ids}"
                )
    bad = results["results"].get("bad_input", {})
    if bad:
        lines += [
            "",
            "| Bad input, 20 Hz, mode track | good sets sent | answered | fraction | of the control's | "
            "mutated sets answered | malformed sets answered |",
            "|---|---|---|---|---|---|---|",
        ]
        for case, r in bad.items():
            if case == "node":
                continue
            rel = r.get("relative_to_control")
            lines.append(
                f"| {case} | {r['good_sent']} | {r['good_answered']} | {r['good_answered_fraction']:.2f} | "
                f"{'-' if rel is None else f'{rel:.2f}'} | {r['bad_answered']} of {r['bad_sent']} | "
                f"{r['malformed_answered']} |"
            )
        n = bad["node"]
        lines.append(
            f"\nNode log: {n['tracebacks']} tracebacks, {n['numpy_warnings']} numpy warnings; RSS "
            f"{n['rss_start_mb']:.0f} MB at the start, {n['rss_end_mb']:.0f} MB at the end, "
            f"peak {n['rss_peak_mb']:.0f} MB"
        )
    for case, r in results["results"].get("training", {}).items():
        lines += [
            "",
            f"Training throughput, {case}: {r['samples_per_s']:.1f} samples/s (compute only, batch {r['batch']})",
        ]
    seconds = results.get("seconds", {})
    if seconds:
        lines += ["", "Wall time per benchmark [s]: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())]
    return "\n".join(lines) + "\n"
