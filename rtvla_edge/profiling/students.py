"""Several student bundles in one profile run: one row each (fp32, int8, int4 ...) against the teacher.

`rtvla-edge profile A B C` profiles A fully (every mode, the teacher, limits) and then times the
student modes of every bundle in the same run, interleaved call by call (A, B, C, A, B, C, ...):
on a shared machine load comes and goes in bursts, and interleaving lets every bundle meet the
same bursts, so the ratios between rows are fair even when the absolute times drift.
"""

from __future__ import annotations

from pathlib import Path

from rtvla_edge.profiling.modes import StudentModes
from rtvla_edge.profiling.timing import StopRule, Timing, stopped_note


def interleaved(fns: list, *, warmup: int, iters: int, stop: StopRule | None = None,
                on_round=lambda done, total: None) -> list[Timing]:
    """`timing.measure` for several callables at once, one call of each per round; with `stop`, the
    rounds end once every callable's median meets it (so the rows keep one count of runs)."""
    import time

    for _ in range(warmup):
        for fn in fns:
            fn()
    timings = [Timing([], warmup, iters, stop_rule=stop) for _ in fns]
    for done in range(1, iters + 1):
        for fn, timing in zip(fns, timings):
            t0, c0 = time.perf_counter(), time.process_time()
            reported = fn() or {}
            timing.samples_ms.append((time.perf_counter() - t0) * 1e3)
            timing.cpu_ms.append((time.process_time() - c0) * 1e3)
            for name, value in reported.items():
                timing.parts.setdefault(name, []).extend(value if isinstance(value, (list, tuple)) else [value])
        on_round(done, iters)
        if stop is not None and done < iters and all(stop.met(t.samples_ms) for t in timings):
            for timing in timings:
                timing.stopped_by_rule, timing.note = True, stopped_note(timing)
            break
    return timings


def student_rows(bundles: list[str | Path], target, threads: int, *, warmup: int, iters: int, tokens: int,
                 teacher_timings: dict, stop: StopRule | None = None, bar=None) -> list[dict]:
    """One row per bundle: its precision, vision-only and vision+language ms, prefill, ms/token, and
    speedups against the teacher as shipped and the first bundle (the reference row)."""
    bar = bar or (lambda label: (lambda done, total: None))
    modes = [StudentModes(b, target, threads) for b in bundles]
    vision = interleaved([m.vision() for m in modes], warmup=warmup, iters=iters, stop=stop,
                         on_round=bar("students vision-only"))
    language = interleaved([m.vision_language(tokens) for m in modes], warmup=warmup, iters=iters, stop=stop,
                           on_round=bar("students vision+language"))
    shipped = teacher_timings.get("teacher_shipped")
    rows = []
    for bundle, m, v, vl in zip(bundles, modes, vision, language):
        manifest = m.bundle.manifest
        graphs = manifest["graphs"]
        rows.append({
            "bundle": str(bundle), "precision": manifest.get("precision", "fp32"),
            "graph_precisions": {g: graphs[g].get("precision", "fp32") for g in ("driving", "resampler", "decoder")},
            "vision_ms": v.stats.p50_ms, "vision_p99_ms": v.stats.p99_ms,
            "driving_graph_ms": v.part("inference_ms").p50_ms,
            "vision_language_ms": vl.stats.p50_ms, "prefill_ms": vl.part("prefill_ms").p50_ms,
            "token_ms": vl.part("token_ms").p50_ms if vl.part("token_ms") else None,
            "iterations": {"vision": len(v.samples_ms), "vision_language": len(vl.samples_ms), "at_most": iters},
            "median_ci95_half_width": {"vision": v.median_half_width, "vision_language": vl.median_half_width},
            "speedup_vs_shipped": shipped.stats.p50_ms / vl.stats.p50_ms if shipped else None,
        })
    first = rows[0]
    for row in rows:
        row["vision_speedup_vs_first"] = first["vision_ms"] / row["vision_ms"]
        row["vision_language_speedup_vs_first"] = first["vision_language_ms"] / row["vision_language_ms"]
    return rows


def teacher_timings_of(report: dict) -> dict[str, Timing]:
    """The teacher modes a `run_profile` report measured, as Timings for `student_rows`' speedups."""
    return {mode: Timing(v["samples_ms"], v["warmup"], v["iterations_requested"])
            for mode, v in report["modes"].items() if mode.startswith("teacher_")}


def student_section(rows: list[dict], tokens: int) -> tuple[str, list[str], list[list[str]], set[int]]:
    """The report section (title, header, rows, right-aligned columns) for `report.sections`."""
    def ms(v):
        return "-" if v is None else f"{v:,.1f}"

    def x(v):
        return "-" if v is None else f"{v:.2f}x"

    body = [[Path(r["bundle"]).name, r["precision"], "/".join(r["graph_precisions"].values()), ms(r["vision_ms"]),
             ms(r["driving_graph_ms"]), ms(r["vision_language_ms"]), ms(r["prefill_ms"]),
             "-" if r["token_ms"] is None else f"{r['token_ms']:.2f}", x(r["vision_speedup_vs_first"]),
             x(r["vision_language_speedup_vs_first"]), x(r["speedup_vs_shipped"]),
             f"{r['iterations']['vision']} / {r['iterations']['vision_language']}"] for r in rows]
    return (f"student bundles side by side (p50 ms, interleaved call by call; {tokens} tokens; ratios vs the first row)",
            ["bundle", "precision", "driving/resampler/decoder", "vision ms", "graph ms", "V+L ms", "prefill ms",
             "ms/token", "vision vs 1st", "V+L vs 1st", "V+L vs shipped teacher", "runs V / V+L"],
            body, {3, 4, 5, 6, 7, 8, 9, 10, 11})
