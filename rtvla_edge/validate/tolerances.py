"""The bars a bundle is held to: which profile sets them for a checkpoint, its fp32 element
tolerances, and the gate limits of each graph precision (limits live in the model profiles)."""

from __future__ import annotations

from rtvla_edge.core.config import StudentConfig
from rtvla_edge.core.profiles import ModelProfile, Tolerance, load_profile


def reference_profile(loaded, profile: str | None) -> ModelProfile:
    """The profile whose tolerances and gates a checkpoint's bundles meet: `profile` if named, else
    the built-in profile the checkpoint was made from. A checkpoint that names no built-in profile
    (training code, a custom TOML that may not exist on this machine) is held to the built-in
    profile of its kind; reports name the profile that set the bar either way."""
    name = profile
    if name is None and loaded.metadata.get("profile_source") == "builtin":
        name = loaded.metadata.get("profile")
    if name is None:
        name = "rtvla-small" if isinstance(loaded.config, StudentConfig) else "simlingo"
    return load_profile(name)


def tolerance_for(loaded, profile: str | None, precision: str) -> tuple[Tolerance, str]:
    """Parity tolerances of `precision` and the name of the profile that set them."""
    source = reference_profile(loaded, profile)
    return source.tolerance(precision), source.name


def limits_for(profile: ModelProfile, precision: str) -> dict[str, float]:
    """Gate limits of one graph precision; an fp32 graph inside a mixed bundle meets fp16's (tightest)."""
    return profile.gate_limits("fp16" if precision == "fp32" else precision)


def reduced_limits(profile: ModelProfile, per_graph: dict[str, str]) -> dict[str, dict[str, float]]:
    """graph -> its precision's gate limits, for the graphs below fp32 (what a target's gates hold them to)."""
    return {graph: limits_for(profile, precision) for graph, precision in per_graph.items() if precision != "fp32"}
