"""The plan a demo run prints before it starts: what is cached, what it will cost here, and whether
this machine can hold it (`costs.check_resources`)."""

from __future__ import annotations

from rtvla_edge.demo.costs import Estimate, check_resources, estimate, probe_machine
from rtvla_edge.demo.pipeline import STUDENTS, TEACHER, demo_root, missing_artefacts
from rtvla_edge.demo.reference import REFERENCES
from rtvla_edge.runtime.cpu import cpu_int8_support


def model_sizes() -> dict[str, int]:
    """Parameters of the demo's student(s) and teacher, from a meta-device build (no storage)."""
    from rtvla_edge.core.profiles import load_profile
    from rtvla_edge.models.stats import count_parameters, meta_model

    def parameters(profile: str) -> int:
        return count_parameters(meta_model(load_profile(profile).config))

    return {"student": sum(parameters(s.profile) for s in STUDENTS), "teacher": parameters(TEACHER.profile)}


def plan_demo(budget_s: float, *, check: bool = True) -> Estimate:
    """Probe this machine, estimate the run, and refuse it (ResourceError) when disk or memory lack."""
    root = demo_root()
    reference = REFERENCES[cpu_int8_support()["int8_fast_path"]]  # the run whose int8 recipe matches
    plan = estimate(reference, probe_machine(), missing_artefacts(root), model_sizes(), budget_s)
    if check:
        check_resources(plan, root)
    return plan
