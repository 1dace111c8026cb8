"""`rtvla-edge demo`: the main job, cold or warm, with its cost said up front.

    from rtvla_edge.demo import plan_demo, run_demo
    plan = plan_demo(300.0)          # probe, estimate; ResourceError if disk or memory lack
    report = run_demo(300.0, plan=plan)

    costs.py     the estimate (reference figures scaled by a machine probe), the disk/memory refusal
    reference.py the per-phase figures of a measured cold run
    plan.py      what a run here must build, and its estimate
    pipeline.py  the two build lanes side by side, then profiling
    (the `demo` command: rtvla_edge/cli/demo.py)

Names resolve on first use: importing the pipeline loads torch and onnxruntime, which a caller
that only plans (`plan_demo`) does not need.
"""

from importlib import import_module

_FACE = {
    "Estimate": "costs", "check_resources": "costs", "estimate": "costs", "format_estimate": "costs",
    "probe_machine": "costs", "plan_demo": "plan", "STUDENTS": "pipeline", "TEACHER": "pipeline",
    "run_demo": "pipeline",
}
__all__ = sorted(_FACE)


def __getattr__(name: str):
    if name not in _FACE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"rtvla_edge.demo.{_FACE[name]}"), name)
