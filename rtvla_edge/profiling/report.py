"""The profile report: data first (a JSON-ready dict), then a terminal table and Markdown from it.

The headline table has the rows of the paper's Table 1, plus SimLingo KV-cached and vision-only,
which the paper does not measure. Every speedup is teacher / student of two p50 latencies from
this same report; the paper's A100 figures sit in their own column, for shape, never in a ratio.
A teacher that is not the true-size `simlingo` profile is never labelled SimLingo.
"""

from __future__ import annotations

from rtvla_edge.profiling.machine import Limits
from rtvla_edge.profiling.timing import Timing

FORMAT = "rtvla-edge/profile"
SCHEMA_VERSION = 1

# (mode, modality, decoding, paper's A100 ms for this row, or None)
ROWS = (
    ("teacher_shipped", "Vision+Language", "as shipped (no KV cache)", 1544.34),
    ("teacher_kv", "Vision+Language", "KV-cached", None),
    ("teacher_vision", "Vision", "-", None),
    ("student_vision_language", "Vision+Language", "KV-cached", 196.0),
    ("student_vision", "Vision", "-", 34.48),
)
PAPER_NOTE = ("paper column: RT-VLA paper, Table 1, one A100 40GB; its 41.11 ms vision-only row is SimLingo-BASE "
              "(CarLLaVA), another model, so the SimLingo vision-only row has no paper figure")
# (name, teacher mode, student mode): speedup = teacher p50 / student p50
SPEEDUPS = (
    ("vision_language_vs_shipped", "teacher_shipped", "student_vision_language"),  # paper: 1544.34 / 196 = 7.9x
    ("vision_language_vs_kv", "teacher_kv", "student_vision_language"),
    ("vision_vs_teacher_vision", "teacher_vision", "student_vision"),
    ("vision_vs_shipped", "teacher_shipped", "student_vision"),  # paper: 1544.34 / 34.48 = 44.8x
    ("teacher_kv_vs_shipped", "teacher_shipped", "teacher_kv"),
)
SAME_MODE = {"teacher_kv": "teacher_shipped", "student_vision_language": "teacher_kv", "student_vision": "teacher_vision"}


def model_labels(student_profile: str | None, teacher_profile: str | None) -> dict[str, str]:
    teacher = "SimLingo" if teacher_profile == "simlingo" else f"{teacher_profile} (SimLingo-shaped, not its size)"
    return {"teacher": teacher, "student": f"RT-VLA ({student_profile})"}


def ratio(timings: dict[str, Timing], numerator: str, denominator: str) -> float | None:
    if numerator not in timings or denominator not in timings:
        return None
    return timings[numerator].stats.p50_ms / timings[denominator].stats.p50_ms


def build_report(*, settings: dict, stamp: dict, limits: list[Limits], timings: dict[str, Timing],
                 descriptions: dict[str, str], efficiency: dict, graphs: dict, eager: dict,
                 student_profile: str | None, teacher_profile: str | None, notes: list[str],
                 trace: dict | None) -> dict:
    labels = model_labels(student_profile, teacher_profile)
    table = []
    for mode, modality, decoding, paper in ROWS:
        if mode not in timings:
            continue
        timing = timings[mode]
        stats = timing.stats
        same = SAME_MODE.get(mode)
        table.append({
            "model": labels[mode.split("_", 1)[0]], "mode": mode, "modality": modality, "decoding": decoding,
            "ms_per_frame": stats.p50_ms, "p99_ms": stats.p99_ms, "iterations": stats.count,
            "iterations_requested": timing.iterations_requested, "truncated": timing.truncated,
            "speedup_vs_shipped": ratio(timings, "teacher_shipped", mode),
            "speedup_vs_same_mode_teacher": ratio(timings, same, mode) if same else None,
            "paper_a100_ms": paper,
        })
    speedups = {name: ratio(timings, teacher, student) for name, teacher, student in SPEEDUPS}
    speedups["statistic"] = "p50_ms"
    if "student_eager" in timings:
        eager = {**eager, "onnxruntime_graph_p50_ms": timings["student_vision"].part("inference_ms").p50_ms,
                 "eager_p50_ms": timings["student_eager"].stats.p50_ms,
                 # CPU time per call (all threads): what each runtime spends, beside what the wall clock says
                 "onnxruntime_step_cpu_p50_ms": timings["student_vision"].cpu.p50_ms,
                 "eager_cpu_p50_ms": timings["student_eager"].cpu.p50_ms}
        eager["speedup_onnxruntime_over_eager"] = eager["eager_p50_ms"] / eager["onnxruntime_graph_p50_ms"]
    notes = list(notes) + [f"{mode}: {t.note}" for mode, t in timings.items() if t.note]
    notes += [f"{name}: {e['note']}" for name, e in efficiency.items() if e.get("note")]
    if teacher_profile is not None and teacher_profile != "simlingo":
        notes.append(f"teacher {teacher_profile} is a SimLingo-shaped model at another size: its rows say nothing "
                     f"about SimLingo's real latency (profile `simlingo` for that)")
    notes.append(PAPER_NOTE)
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "settings": settings,
        "stamp": stamp,
        "limits": {"before": limits[0].to_json(), "after": limits[-1].to_json(),
                   "fractions_against": "the higher GEMM peak of the two measurements"},
        "graphs": graphs,
        "modes": {mode: {"description": descriptions.get(mode, ""), **t.to_json()} for mode, t in timings.items()},
        "table": table,
        "speedups": speedups,
        "eager": eager,
        "efficiency": efficiency,
        "notes": notes,
        "trace": trace,
    }


# --- rendering ------------------------------------------------------------------------------------
def _ms(value) -> str:
    return "-" if value is None else f"{value:,.1f}"


def _x(value) -> str:
    return "-" if value is None else f"{value:.1f}x"


def _pct(value) -> str:
    return "-" if value is None else f"{value:.0%}"


def sections(report: dict) -> list[tuple[str, list[str], list[list[str]], set[int]]]:
    """(title, header, rows, right-aligned columns) of every table, shared by both renderings."""
    s, out = report["settings"], []
    out.append((
        f"ms per frame: p50 of the timed runs after warm-up; {s['provider']}, {s['threads']} threads, "
        f"{s['tokens']} commentary tokens",
        ["model", "modality", "decoding", "ms/frame", "p99 ms", "runs", "vs shipped", "vs same-mode teacher", "paper A100 ms"],
        [[r["model"], r["modality"], r["decoding"], _ms(r["ms_per_frame"]), _ms(r["p99_ms"]),
          f"{r['iterations']}/{r['iterations_requested']}" + ("*" if r["truncated"] else ""),
          _x(r["speedup_vs_shipped"]), _x(r["speedup_vs_same_mode_teacher"]), _ms(r["paper_a100_ms"])]
         for r in report["table"]],
        {3, 4, 5, 6, 7, 8},
    ))
    if report.get("students"):  # `profile A B C`: one row per student bundle, timed side by side
        from rtvla_edge.profiling.students import student_section

        out.append(student_section(report["students"], s["tokens"]))
    modes = report["modes"]
    parts = []
    for mode, part, label in (("student_vision_language", "prefill_ms", "student prefill (resampler + prompt + 1st token)"),
                              ("student_vision_language", "token_ms", "student decode, per token"),
                              ("teacher_kv", "prefill_ms", "teacher prefill, KV-cached"),
                              ("teacher_kv", "token_ms", "teacher decode per token, KV-cached"),
                              ("teacher_shipped", "token_ms", "teacher per token, as shipped (whole sequence)")):
        stats = modes.get(mode, {}).get("parts", {}).get(part)
        if stats:
            parts.append([label, _ms(stats["p50_ms"]), _ms(stats["p90_ms"]), _ms(stats["p99_ms"]), _ms(stats["max_ms"]),
                          str(stats["count"])])
    if parts:
        out.append(("language: prefill and per-token decode (ms)", ["part", "p50", "p90", "p99", "max", "samples"],
                    parts, {1, 2, 3, 4, 5}))
    eager = report["eager"]
    if eager.get("available"):
        out.append(("driving graph alone: onnxruntime vs PyTorch eager (same checkpoint, same threads)",
                    ["runtime", "p50 ms", "speedup", "CPU ms per call (all threads)"],
                    [["onnxruntime", _ms(eager["onnxruntime_graph_p50_ms"]), _x(eager["speedup_onnxruntime_over_eager"]),
                      _ms(eager["onnxruntime_step_cpu_p50_ms"])],
                     ["PyTorch eager", _ms(eager["eager_p50_ms"]), "1.0x", _ms(eager["eager_cpu_p50_ms"])]], {1, 2, 3}))
    rows = []
    for name, e in report["efficiency"].items():
        if "achieved_gflops" in e:
            rows.append([name, _ms(e["latency_ms"]), f"{e['gflops_per_frame']:,.4g} GFLOP", f"{e['achieved_gflops']:,.1f} GFLOP/s",
                         _pct(e["fraction_of_gemm_peak"]), _pct(e["fraction_of_gemm_numpy"]),
                         _pct(e["fraction_of_gemm_peak_per_cpu_s"]), "-"])
        elif "achieved_gbs" in e:
            rows.append([name, _ms(e["latency_ms"]), f"{e['weight_bytes_per_step'] / 1e6:,.1f} MB", f"{e['achieved_gbs']:,.1f} GB/s",
                         "-", "-", "-", _pct(e["fraction_of_bandwidth"])])
    if rows:
        b, a = report["limits"]["before"], report["limits"]["after"]
        limits = (f"fp32 GEMM {b['gemm_n']}^3, before/after: numpy {b['gemm_gflops_numpy']:.0f}/{a['gemm_gflops_numpy']:.0f}, "
                  f"onnxruntime {_ms(b['gemm_gflops_ort'])}/{_ms(a['gemm_gflops_ort'])} GFLOP/s, per CPU-second "
                  f"{b['gemm_gflops_per_cpu_s_peak']:.0f}/{a['gemm_gflops_per_cpu_s_peak']:.0f}; read bandwidth "
                  f"{b['bandwidth_gbs']:.0f}/{a['bandwidth_gbs']:.0f} GB/s")
        out.append((f"fraction of the machine's measured limits ({limits})",
                    ["graph", "p50 ms", "work", "achieved", "of GEMM peak", "of numpy GEMM", "of GEMM per CPU-s",
                     "of bandwidth"],
                    rows, {1, 2, 3, 4, 5, 6, 7}))
    trace = report.get("trace")
    for name, summary in (trace or {}).get("graphs", {}).items():
        out.append((f"trace {name}: {summary['runs']} run(s), {summary['run_ms']:.1f} ms/run, kernels "
                    f"{summary['kernel_share']:.0%} of it ({summary['file']})",
                    ["op", "share", "ms/run", "nodes/run"],
                    [[o["op"], f"{o['share']:.1%}", f"{o['ms_per_run']:.2f}", str(o["nodes"])] for o in summary["top_ops"][:10]],
                    {1, 2, 3}))
    return out


def stamp_lines(report: dict) -> list[str]:
    st = report["stamp"]
    v = st["versions"]
    load = st["machine_load"]
    return [
        f"machine: {st['cpu']}, {st['physical_cores']} cores, {st['threads']} threads used; GPU: {'; '.join(st['gpus'])}",
        f"providers in use: {', '.join(st['providers_in_use'])}; precision: bundle {st['precision']['bundle']}, "
        f"execution {st['precision']['execution']}",
        "graphs ran on: " + "; ".join(
            f"{model} {g['graph']}: {g['backend']} {g['device']}" + (f" {g['precision']}" if g["precision"] else "")
            for model, graphs in st["graph_sessions"].items() for g in graphs),
        f"versions: rtvla-edge {v['rtvla-edge']}, onnxruntime {v['onnxruntime']}, torch {v['torch'] or 'absent'}, "
        f"numpy {v['numpy']}",
        f"student bundle {st['student_bundle']['path']} (manifest sha256 {st['student_bundle']['manifest_sha256'][:12]})"
        + (f"; teacher bundle {st['teacher_bundle']['path']} (manifest sha256 {st['teacher_bundle']['manifest_sha256'][:12]})"
           if st["teacher_bundle"] else ""),
        f"load average {load['load_average_start'][0]:.2f} -> {load['load_average_end'][0]:.2f}; other processes' CPU share "
        f"during the run: {_pct(load['others_cpu_share'])}",
    ]


def format_table(header: list[str], rows: list[list[str]], right: set[int]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def fmt(row):
        return "  ".join(str(c).rjust(w) if i in right else str(c).ljust(w) for i, (c, w) in enumerate(zip(row, widths))).rstrip()

    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)])


def render_text(report: dict) -> str:
    blocks = [f"{title}\n{format_table(header, rows, right)}" for title, header, rows, right in sections(report)]
    blocks.append("\n".join(stamp_lines(report)))
    blocks.append("notes:\n" + "\n".join(f"- {n}" for n in report["notes"]))
    return "\n\n".join(blocks)


def render_markdown(report: dict) -> str:
    blocks = ["# rtvla-edge profile"]
    for title, header, rows, right in sections(report):
        align = ["---:" if i in right else ":---" for i in range(len(header))]
        lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
        lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
        blocks.append(f"**{title}**\n\n" + "\n".join(lines))
    blocks.append("\n".join(f"- {line}" for line in stamp_lines(report)))
    blocks.append("Notes:\n\n" + "\n".join(f"- {n}" for n in report["notes"]))
    return "\n\n".join(blocks) + "\n"
