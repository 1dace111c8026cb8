"""Model profiles: a named architecture plus its parity tolerances, read from TOML with `tomllib`.

`--profile` everywhere accepts a built-in name (`rtvla_edge/profiles/*.toml`) or the path of a TOML
file of the same layout, so users can describe their own student sizes.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from rtvla_edge.core.config import ModelConfig, from_dict
from rtvla_edge.core.errors import ProfileError, ProfileFileError, UnknownProfileError
from rtvla_edge.core.untrusted import read_toml

MAX_PROFILE_BYTES = 1 << 20  # a profile is ~1 kB of TOML
PRECISIONS = ("fp32", "fp16")  # element tolerances ([tolerances.*]): fp32 parity, and fp16's tensor check
GATE_PRECISIONS = ("fp16", "int8", "int4")  # task-level gates ([gates.*], rtvla_edge.validate.gates)
# The gate schema: metric -> (graph, "max" | "min"), which graph a metric judges and which side of its
# limit passes. Profiles name limits by these metrics; the gates (rtvla_edge.validate.gates) measure them.
METRICS = {
    "path_max_m": ("driving", "max"), "path_p99_m": ("driving", "max"),
    "speed_max_m": ("driving", "max"), "speed_p99_m": ("driving", "max"),
    "path_max_rel": ("driving", "max"), "path_p99_rel": ("driving", "max"),
    "speed_max_rel": ("driving", "max"), "speed_p99_rel": ("driving", "max"),
    "visual_cosine_min": ("driving", "min"),
    "latents_cosine_min": ("resampler", "min"),
    "ppl_ratio": ("decoder", "max"), "kl_mean": ("decoder", "max"), "kl_p99": ("decoder", "max"),
    "same_top1": ("decoder", "min"), "greedy_agreement": ("decoder", "min"),
}
# What a student profile without its own [gates.<precision>] table is held to (the reasons are there).
STUDENT_GATES = "gates/student.toml"


@dataclass(frozen=True)
class Tolerance:
    atol: float
    rtol: float


@dataclass(frozen=True)
class ModelProfile:
    name: str
    description: str
    config: ModelConfig
    tolerances: dict[str, Tolerance]
    source: str  # "builtin" or the file path
    gates: dict[str, dict[str, float]] = field(default_factory=dict)  # precision -> metric -> limit

    def tolerance(self, precision: str) -> Tolerance:
        if precision not in self.tolerances:
            raise ProfileError(
                f"profile {self.name!r}: no tolerances for precision {precision!r}; "
                f"it has {sorted(self.tolerances)}"
            )
        return self.tolerances[precision]

    def gate_limits(self, precision: str) -> dict[str, float]:
        if precision not in self.gates:
            raise ProfileError(
                f"profile {self.name!r}: no [gates.{precision}] limits; it has gates for {sorted(self.gates)}")
        return self.gates[precision]


def read_profile_file(path: Path, what: str) -> dict:
    """A model or target profile given by path, through the reader for files handed in."""
    return read_toml(path, MAX_PROFILE_BYTES, label=f"{what} {path}", kind=f"a {what}", error=ProfileFileError)


def _builtin_dir():
    return resources.files("rtvla_edge") / "profiles"


def builtin_profile_names() -> list[str]:
    return sorted(p.name[: -len(".toml")] for p in _builtin_dir().iterdir() if p.name.endswith(".toml"))


def load_profile(name_or_path: str | Path) -> ModelProfile:
    """A built-in profile by name, or a profile TOML file by path."""
    data, source = _read_profile(str(name_or_path))
    return profile_from_dict(data, source=source, default_name=Path(str(name_or_path)).stem)


def profile_from_dict(data: dict, source: str, default_name: str) -> ModelProfile:
    name = data.get("name", default_name)
    if "model" not in data:
        raise ProfileError(f"profile {name!r} ({source}): expected a [model] table, found keys {sorted(data)}")
    tolerances = {}
    for precision, tol in data.get("tolerances", {}).items():
        if precision not in PRECISIONS or not isinstance(tol, dict) or set(tol) != {"atol", "rtol"}:
            raise ProfileError(
                f"profile {name!r}: [tolerances.{precision}] must be one of {PRECISIONS} with atol and rtol, "
                f"found {tol!r}"
            )
        tolerances[precision] = Tolerance(float(tol["atol"]), float(tol["rtol"]))
    config = from_dict(data["model"])
    return ModelProfile(
        name=name,
        description=data.get("description", ""),
        config=config,
        tolerances=tolerances,
        source=source,
        gates=_gate_limits(name, data.get("gates", {}), config),
    )


def _gate_limits(name: str, data: dict, config: ModelConfig) -> dict[str, dict[str, float]]:
    """The profile's [gates.<precision>] tables over the student defaults (STUDENT_GATES), metric by metric."""
    if not isinstance(data, dict):
        raise ProfileError(f"profile {name!r}: [gates] must be a table of precisions, found {data!r}")
    gates = {}
    defaults = _student_gates() if config.kind == "student" else {}
    for precision in dict.fromkeys([*defaults, *data]):
        limits = data.get(precision, {})
        if precision not in GATE_PRECISIONS or not isinstance(limits, dict):
            raise ProfileError(f"profile {name!r}: [gates.{precision}] must be one of {GATE_PRECISIONS}, found {limits!r}")
        unknown = set(limits) - set(METRICS)
        if unknown:
            raise ProfileError(f"profile {name!r}: [gates.{precision}] has unknown metrics {sorted(unknown)}; "
                               f"known: {sorted(METRICS)}")
        bad = {k: v for k, v in limits.items() if isinstance(v, bool) or not isinstance(v, (int, float))}
        if bad:
            raise ProfileError(f"profile {name!r}: [gates.{precision}] limits must be numbers, found {bad}")
        gates[precision] = {**defaults.get(precision, {}), **{k: float(v) for k, v in limits.items()}}
    return gates


def _student_gates() -> dict[str, dict[str, float]]:
    data = tomllib.loads((_builtin_dir() / STUDENT_GATES).read_text())  # package data, not a file handed in
    return {precision: {k: float(v) for k, v in limits.items()} for precision, limits in data.items()}


def _read_profile(name_or_path: str) -> tuple[dict, str]:
    builtin = _builtin_dir() / f"{name_or_path}.toml"
    if "/" not in name_or_path and not name_or_path.endswith(".toml") and builtin.is_file():
        return tomllib.loads(builtin.read_text()), "builtin"  # package data, not a file handed in
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.is_file():
        return read_profile_file(path, "profile"), str(path)
    raise UnknownProfileError(
        f"unknown profile {name_or_path!r}: expected a built-in name ({', '.join(builtin_profile_names())}) "
        f"or the path of a profile .toml file"
    )
