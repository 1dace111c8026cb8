"""`rtvla-edge demo`: the main job (`demo.pipeline`); results on stdout, progress and the plan on stderr."""

from __future__ import annotations

import click

from rtvla_edge.cli.common import emit, json_option, progress


@click.command("demo")
@click.option("--budget", default=300.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Seconds the whole demo should take: the plan says before it starts whether this machine can, "
                   "and the report compares.")
@click.option("--plan", "plan_only", is_flag=True,
              help="Print what the run would cost here (time, disk, memory) and whether it fits, then stop.")
@json_option
def demo_cmd(budget, plan_only, as_json) -> None:
    """Init, export, validate and profile the default student against the true-size SimLingo teacher.

    Seeded random weights (untrained): rtvla-small and simlingo at their real sizes, cached under
    $RTVLA_EDGE_CACHE/demo (default ~/.cache/rtvla-edge/demo), so a second run starts at profiling.
    Before starting it prints its cost estimate and refuses (exit 1) when free disk or available
    memory cannot hold the run; at the end, the Table-1-shaped comparison, what it chose (how many
    runs each figure rests on), and what it cost against the estimate.

    \b
    rtvla-edge demo
    rtvla-edge demo --plan
    rtvla-edge demo --json > demo.json
    """
    from rtvla_edge.demo.costs import format_estimate
    from rtvla_edge.demo.plan import plan_demo

    plan = plan_demo(budget)
    if plan_only:
        emit(plan.to_json(), as_json, format_estimate(plan))
        return
    progress(format_estimate(plan))

    from rtvla_edge.demo.costs import render_costs
    from rtvla_edge.demo.pipeline import run_demo
    from rtvla_edge.profiling.progress import ProgressBar
    from rtvla_edge.profiling.report import render_text

    report = run_demo(budget_s=budget, progress=progress, bar=ProgressBar(), plan=plan)
    demo = report["demo"]
    lines = [f"demo: {'cold' if demo['cold'] else 'warm'} run, {demo['wall_s']:.0f} s of a {demo['budget_s']:.0f} s budget; "
             f"cache {demo['cache']}"]
    lines += [f"  {step:<28} {seconds:7.1f} s  ({demo['steps_cpu_s'][step]:6.1f} CPU s)"
              for step, seconds in demo["steps_s"].items()]
    lanes = demo["lanes_s"]
    lines.append(f"  lanes side by side: teacher {lanes['teacher']:.1f} s, student {lanes['student']:.1f} s, "
                 f"profiling started at {lanes['both']:.1f} s")
    lines += [f"  chose: {choice}" for choice in demo["choices"]]
    lines += render_costs(demo)
    emit(report, as_json, "\n".join(lines) + "\n\n" + render_text(report))
