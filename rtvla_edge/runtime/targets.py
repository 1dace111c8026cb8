"""Target profiles (`rtvla_edge/profiles/targets/*.toml`): how to run the bundles on a kind of machine.

A target names the providers in priority order (onnxruntime's, or the OpenVINO backend), the
execution precision it implies, session settings (threads, spinning) and per-provider options.
`--provider cpu|cuda|tensorrt|openvino|...` selects the built-in target of that name; a path to a
TOML file of the same layout also works.

    name, description, providers = [...], precision, note (optional)
    [session]                   threads = 0 (physical cores) | N, spin = true | false
    [provider_options.<alias>]  string values, passed to onnxruntime (or OpenVINO) as they are;
                                `~` and $RTVLA_EDGE_CACHE (default ~/.cache/rtvla-edge) are expanded
    [graph_providers]           <graph> = [...]: providers for one graph, over `providers`
    [gate]                      bounds against the fp32 reference (validate --provider: the checkpoint)
                                in the student gates' driving and resampler metrics (path_max_m,
                                visual_cosine_min, latents_cosine_min, ...), and `reason`: what
                                they protect. Fixed before measuring.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from rtvla_edge.core.errors import ProfileError, ProviderError, UnknownProfileError
from rtvla_edge.core.paths import CACHE_ENV, cache_root
from rtvla_edge.core.profiles import METRICS, read_profile_file
from rtvla_edge.runtime.gated_targets import execution_key
from rtvla_edge.runtime.openvino_backend import precision_hint
from rtvla_edge.runtime.session import PROVIDERS, SessionConfig, resolve_providers

@dataclass(frozen=True)
class Target:
    name: str
    description: str
    providers: tuple[str, ...]
    precision: str
    threads: int | None  # None: the machine's physical cores
    spin: bool
    provider_options: dict[str, dict[str, str]] = field(default_factory=dict)
    note: str = ""
    source: str = "builtin"
    graph_providers: dict[str, tuple[str, ...]] = field(default_factory=dict)
    gate: dict[str, float] = field(default_factory=dict)  # [gate] limits against onnxruntime fp32
    gate_reason: str = ""

    def session_config(self, threads: int | None = None, **overrides) -> SessionConfig:
        """A SessionConfig for this target; `threads` (from --threads) wins over the target's."""
        return SessionConfig(providers=self.providers, threads=threads or self.threads, spin=self.spin,
                             provider_options=self.provider_options, graph_providers=self.graph_providers,
                             **overrides)

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def gates_per_target(target: Target) -> bool:
    """Whether a bundle must be gated on `target` itself: it runs graphs on a backend other than
    onnxruntime (OpenVINO), where the bundle's own proof, measured on onnxruntime, does not carry over."""
    return target.providers[0] == "openvino"


def target_hint(target: Target) -> str:
    """The OpenVINO inference precision hint `target` asks for (the backend's default where it names none)."""
    return precision_hint(target.provider_options)


def gated_on_entry(target: Target) -> dict:
    """The manifest's gated_on entry of a bundle gated on `target`: {execution key: the target and the
    report file that holds its gates' figures}."""
    key = execution_key(target_hint(target))
    return {key: {"target": target.name, "target_source": target.source, "report": f"gates-{key.replace('/', '-')}.json"}}


def _builtin_dir():
    return resources.files("rtvla_edge") / "profiles" / "targets"


def builtin_target_names() -> list[str]:
    return sorted(p.name[: -len(".toml")] for p in _builtin_dir().iterdir() if p.name.endswith(".toml"))


def load_target(name_or_path: str) -> Target:
    builtin = _builtin_dir() / f"{name_or_path}.toml"
    if builtin.is_file():
        data, source = tomllib.loads(builtin.read_text()), "builtin"  # package data, not a file handed in
    elif name_or_path.endswith(".toml") and Path(name_or_path).is_file():
        data, source = read_profile_file(Path(name_or_path), "target"), name_or_path
    else:
        raise UnknownProfileError(f"unknown target {name_or_path!r}: expected one of {builtin_target_names()} "
                                  f"or the path of a target .toml file")
    return target_from_dict(data, source)


def target_from_dict(data: dict, source: str) -> Target:
    name = data.get("name", "?")
    unknown = set(data) - {"name", "description", "providers", "precision", "note", "session", "provider_options",
                           "graph_providers", "gate"}
    if unknown:
        raise ProfileError(f"target {name!r} ({source}): unknown keys {sorted(unknown)}")
    tables = [key for key in ("session", "provider_options", "graph_providers", "gate")
              if not isinstance(data.get(key, {}), dict)]
    if tables:
        raise ProfileError(f"target {name!r} ({source}): {tables} must be tables")
    providers = _providers(name, source, "providers", data.get("providers"))
    graph_providers = {graph: _providers(name, source, f"graph_providers.{graph}", value)
                       for graph, value in data.get("graph_providers", {}).items()}
    session = data.get("session", {})
    threads = session.get("threads", 0)
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 0:
        raise ProfileError(f"target {name!r} ({source}): session.threads must be an int >= 0, found {threads!r}")
    gate, gate_reason = _gate(name, source, data.get("gate", {}))
    options = {}
    for alias, values in data.get("provider_options", {}).items():
        if alias not in PROVIDERS or not isinstance(values, dict):
            raise ProfileError(f"target {name!r} ({source}): [provider_options.{alias}] is not a provider table")
        options[alias] = {key: _expand(str(value)) for key, value in values.items()}
    return Target(name=name, description=data.get("description", ""), providers=providers,
                  precision=data.get("precision", "fp32"), threads=threads or None,
                  spin=bool(session.get("spin", True)), provider_options=options, note=data.get("note", ""),
                  source=source, graph_providers=graph_providers, gate=gate, gate_reason=gate_reason)


def _providers(name: str, source: str, key: str, providers: object) -> tuple[str, ...]:
    if not isinstance(providers, list) or not providers or not all(p in PROVIDERS for p in providers):
        raise ProfileError(f"target {name!r} ({source}): {key} must be a list of {sorted(PROVIDERS)}, found {providers!r}")
    try:
        resolve_providers(providers)  # an order the session would refuse is refused here, at load
    except ProviderError as exc:
        raise ProfileError(f"target {name!r} ({source}): {key}: {exc}") from None
    return tuple(providers)


# A target's gate compares the graphs a backend runs against onnxruntime fp32: driving and resampler
# metrics, named as the student gates name them (validate.gates computes and judges them).
GATE_METRICS = sorted(m for m, (graph, _) in METRICS.items() if graph in ("driving", "resampler"))


def _gate(name: str, source: str, gate: dict) -> tuple[dict[str, float], str]:
    """A [gate] table -> (limits, reason): known metrics, each a number, and what they protect."""
    limits = {key: value for key, value in gate.items() if key != "reason"}
    unknown = sorted(set(limits) - set(GATE_METRICS))
    bad = sorted(k for k, v in limits.items() if isinstance(v, bool) or not isinstance(v, (int, float)))
    reason = gate.get("reason", "")
    if unknown or bad or (limits and (not isinstance(reason, str) or not reason)):
        raise ProfileError(f"target {name!r} ({source}): [gate] takes numbers for {GATE_METRICS} and a `reason` "
                           f"string; found unknown {unknown}, non-numbers {bad}, reason {reason!r}")
    return {k: float(v) for k, v in limits.items()}, reason


def _expand(value: str) -> str:
    if f"${CACHE_ENV}" in value:
        value = value.replace(f"${CACHE_ENV}", str(cache_root()))
    return os.path.expanduser(value)
