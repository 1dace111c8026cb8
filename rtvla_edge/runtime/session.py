"""Sessions with an explicit provider policy and latency-oriented options: onnxruntime's, or
OpenVINO's runtime behind the same interface (`openvino`, runtime/openvino_backend.py).

onnxruntime quietly runs on the CPU when a requested CUDA or TensorRT provider fails to load (a
missing libcudnn is a warning in its log, not an error). Here the providers actually in use are
compared with those asked for after the session opens: a miss is a `ProviderError`, or, only when
the caller allowed it, a downgrade that is logged and recorded in `SessionStatus`.

`openvino` is a backend rather than an onnxruntime provider: it takes a whole graph or none, so it
may only come first, and only `cpu` may follow it, as where a graph goes when OpenVINO cannot take
it and the caller allowed a downgrade. `SessionStatus` records which backend and device ran each
graph, and at which precision the backend compiled it.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import onnxruntime as ort

from rtvla_edge.core.errors import BackendUnavailableError, BackendUnsupportedError, BundleError, ProviderError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.runtime import denormals
from rtvla_edge.runtime.cpu import check_int8_weights_fit
from rtvla_edge.runtime.gated_targets import openvino_refusal
from rtvla_edge.runtime.openvino_backend import open_openvino, precision_hint
from rtvla_edge.runtime.openvino_backend import NAME as OPENVINO

log = logging.getLogger("rtvla_edge.runtime")

ORT_DTYPES = {"tensor(float)": "float32", "tensor(float16)": "float16", "tensor(int64)": "int64",
              "tensor(int32)": "int32", "tensor(uint8)": "uint8", "tensor(bool)": "bool"}  # -> manifest dtypes
PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "openvino": OPENVINO,
}


@dataclass(frozen=True)
class SessionStatus:
    requested: tuple[str, ...]  # provider names (onnxruntime's, or "OpenVINO"), in priority order
    in_use: tuple[str, ...]
    downgraded: bool = False
    reason: str = ""
    graph: str = ""  # the bundle graph's name, where the session was opened by open_graph
    backend: str = "onnxruntime"  # what ran the graph: "onnxruntime" | "openvino"
    device: str = "cpu"  # onnxruntime: the alias of its first provider in use; OpenVINO: "CPU (<its name>)"
    precision: str = ""  # the precision the backend compiled for, where it reports one (OpenVINO: f32, bf16)

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class SessionConfig:
    """How to open every session of a runner.

    threads: intra-op threads; None = the machine's physical cores (hyper-threads add jitter, not speed
    on GEMM-bound graphs). Execution is sequential with one inter-op thread: our graphs are chains, and
    a second pool only competes for the same cores. Spinning stays on so a worker does not sleep and
    pay a wake-up on every frame (costs idle CPU; set spin=False for a shared machine). The memory arena
    stays on: with fixed input shapes every frame reuses the same blocks, no per-frame malloc.
    """

    providers: tuple[str, ...] = ("cpu",)
    allow_downgrade: bool = False
    threads: int | None = None
    spin: bool = True
    # onnxruntime repacks constant GEMM weights into its kernel layout at load. Measured on rtvla-small's
    # decoder: 13.2 ms/token with packing vs 16.0 without, at 720 MB vs 313 MB resident. Keep it for
    # latency; turn it off where memory is the tighter budget.
    prepack_weights: bool = True
    # FTZ/DAZ: x86 arithmetic on denormals is many times slower, and the driving LM's causal
    # softmaxes make them on every frame where MLAS runs its AVX-512 exp (exp of the finfo.min mask; its
    # AVX2 kernel returns 0 there, but any op may still make them). onnxruntime's flag covers its
    # pool and the thread that opens the session; the runners set it on whichever thread calls them
    # (runtime/denormals.py). On a thread that existed before the open, rtvla-small's int8 frame took
    # 116.0 ms with onnxruntime's flag alone and 105.0 with both (benchmarks/denormal_threads.py).
    # Values below 1.2e-38 become 0, so it cannot move a parity figure: on by default.
    flush_denormals: bool = True
    provider_options: dict = field(default_factory=dict)  # {"cuda": {...}, "tensorrt": {...}, "openvino": {...}}
    # Providers for one graph by name, over `providers` (a target's [graph_providers]): how a target
    # puts the KV decoder on onnxruntime while the other graphs run on OpenVINO, by plan, not as a downgrade.
    graph_providers: dict = field(default_factory=dict)  # {"decoder": ("cpu",)}
    # The gates open a bundle's graphs on a target to judge them there: the manifest's gated_on record
    # (runtime/gated_targets.py) is what they write, so it is not required of them.
    gating: bool = False
    enable_profiling: bool = False
    profile_prefix: str = ""


def one_shot(config: SessionConfig) -> SessionConfig:
    """`config` for a session that runs once and hands over to another (the resampler before the
    decoder, the teacher's prefix and heads): its workers must not spin after the run. Measured on
    rtvla-small, 2 cores: a spinning resampler pool kept the decoder's first ~6 steps at 8-9 ms
    instead of 4.5 ms, and its prefill at 21 ms instead of 15."""
    return dataclasses.replace(config, spin=False)


def resolve_providers(requested: tuple[str, ...] | list[str] | str) -> tuple[str, ...]:
    """Aliases (`cpu`, `cuda`, `tensorrt`, `openvino`) or onnxruntime names -> provider names."""
    if isinstance(requested, str):
        requested = (requested,)
    names = []
    for item in requested:
        name = PROVIDERS.get(item, item)
        if name not in PROVIDERS.values():
            raise ProviderError(
                f"unknown provider {item!r}: expected one of {sorted(PROVIDERS)} "
                f"(this onnxruntime has {ort.get_available_providers()})"
            )
        names.append(name)
    if not names:
        raise ProviderError(f"no provider requested: expected at least one of {sorted(PROVIDERS)}")
    if OPENVINO in names and names not in ([OPENVINO], [OPENVINO, PROVIDERS["cpu"]]):
        raise ProviderError(f"providers {list(requested)}: openvino runs whole graphs, so it comes first and only "
                            f"cpu may follow it (where a graph goes on a downgrade); expected openvino or openvino,cpu")
    return tuple(names)


def physical_cores() -> int:
    try:
        import psutil

        return psutil.cpu_count(logical=False) or os.cpu_count() or 1
    except ModuleNotFoundError:
        return os.cpu_count() or 1


def session_options(config: SessionConfig) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = config.threads or physical_cores()
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_cpu_mem_arena = True
    options.enable_mem_pattern = True
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if config.spin else "0")
    if config.flush_denormals:
        options.add_session_config_entry("session.set_denormal_as_zero", "1")
    if not config.prepack_weights:
        options.add_session_config_entry("session.disable_prepacking", "1")
    options.log_severity_level = 3  # errors only: provider failures are reported by us, not by its log
    if config.enable_profiling:
        options.enable_profiling = True
        options.profile_file_prefix = config.profile_prefix or "ort_profile"
    return options


def open_graph(bundle, name: str, config: SessionConfig) -> tuple[ort.InferenceSession, SessionStatus]:
    """A session on graph `name` of an opened bundle, on the providers `config` names for it, once its
    recipe is known to run right on this CPU (an int8 graph whose weights this CPU's kernels would
    saturate is refused, runtime/cpu.py) and, on OpenVINO, once the bundle was gated there
    (runtime/gated_targets.py)."""
    if name in config.graph_providers:
        config = dataclasses.replace(config, providers=tuple(config.graph_providers[name]))
    requested = resolve_providers(config.providers)
    graph, entry = bundle.graphs[name], bundle.manifest["graphs"][name]
    reason = None
    if requested[0] == OPENVINO:
        reason = openvino_refusal(name, graph, entry, bundle.manifest, precision_hint(config.provider_options),
                                  gating=config.gating)
    if reason and not config.allow_downgrade:
        raise BackendUnsupportedError(f"bundle {bundle.root}: {reason}; run it on onnxruntime (a target's "
                                      f"[graph_providers] {name} = [\"cpu\"]) or allow a downgrade")
    if reason or requested[0] == "CPUExecutionProvider":  # it runs on onnxruntime's CPU kernels
        check_int8_weights_fit(name, entry, bundle.root)
    if reason:
        session, status = _downgrade(bundle.path(name), config, requested, reason)
    else:
        session, status = open_session(bundle.path(name), config, sha256=bundle.manifest["files"][graph.file])
    check_graph_io(session, graph, bundle.root)
    return session, dataclasses.replace(status, graph=name)


def check_graph_io(session: ort.InferenceSession, graph, root) -> None:
    """The graph onnxruntime loaded has the inputs and outputs the manifest describes: the same names,
    dtypes and ranks, and the same size wherever both fix a dim.

    The runtime sizes buffers and checks inputs from the manifest (the driving runner binds its output
    buffers from it); a manifest that disagrees with its graph would otherwise fail at the first run
    as onnxruntime's "invalid dimensions" RuntimeError. A dim symbolic on either side may take any
    size, so only two fixed sizes can disagree.
    """
    for kind, found, listed in (("input", session.get_inputs(), graph.inputs),
                                ("output", session.get_outputs(), graph.outputs)):
        actual = {t.name: t for t in found}
        if set(actual) != {t.name for t in listed}:
            raise BundleError(f"bundle {root}: {graph.file} has {kind}s {sorted(actual)}, the manifest says "
                              f"{sorted(t.name for t in listed)}")
        for tensor in listed:
            onnx = actual[tensor.name]
            dtype = ORT_DTYPES.get(onnx.type, onnx.type)
            shape = tuple(onnx.shape)
            fixed_differ = any(isinstance(a, int) and isinstance(b, int) and a != b
                               for a, b in zip(tensor.shape, shape))
            if dtype != tensor.dtype or len(shape) != len(tensor.shape) or fixed_differ:
                raise BundleError(
                    f"bundle {root}: graph {graph.name} ({graph.file}) {kind} {tensor.name!r}: the manifest says "
                    f"{tensor.dtype} {list(tensor.shape)}, the graph {dtype} {list(shape)}")


def open_session(path, config: SessionConfig, sha256: str | None = None) -> tuple[ort.InferenceSession, SessionStatus]:
    """A session on the graph at `path`. `sha256`: the graph's, where a verified manifest gave it (it
    names OpenVINO's compiled-model cache; without it the file is hashed)."""
    requested = resolve_providers(config.providers)
    if requested[0] == OPENVINO:
        return _open_openvino(path, config, requested, sha256)
    available = ort.get_available_providers()
    missing = [p for p in requested if p not in available]
    if missing and not config.allow_downgrade:
        raise ProviderError(
            f"provider(s) {missing} requested but not in this onnxruntime {ort.__version__}; "
            f"it has {available}"
        )
    usable = [p for p in requested if p in available] or ["CPUExecutionProvider"]
    aliases = {v: k for k, v in PROVIDERS.items()}
    providers = [(p, config.provider_options.get(aliases[p], {})) for p in usable]
    if "CPUExecutionProvider" not in usable:
        providers.append(("CPUExecutionProvider", {}))  # for nodes the accelerator has no kernel for
    session = ort.InferenceSession(str(path), session_options(config), providers=providers)
    if config.flush_denormals:
        denormals.request()  # onnxruntime flushed this thread and its pool; runners flush the threads that run
    in_use = tuple(session.get_providers())
    failed = [p for p in requested if p not in in_use]
    if failed:
        reason = f"requested {list(requested)}, but the session runs on {list(in_use)} ({failed} did not load)"
        if not config.allow_downgrade:
            raise ProviderError(f"{path}: {reason}")
        log.warning("provider downgrade for %s: %s", path, reason)
        return session, SessionStatus(requested, in_use, downgraded=True, reason=reason, device=aliases.get(in_use[0], in_use[0]))
    return session, SessionStatus(requested, in_use, device=aliases.get(in_use[0], in_use[0]))


def _open_openvino(path, config: SessionConfig, requested: tuple[str, ...], sha256: str | None):
    try:
        session = open_openvino(Path(path), sha256 or sha256_file(Path(path)), config.provider_options.get("openvino", {}),
                                config.threads or physical_cores(), config.flush_denormals)
    except (BackendUnavailableError, BackendUnsupportedError) as exc:  # a bad option stays a ProviderError
        if not config.allow_downgrade:
            raise
        return _downgrade(path, config, requested, str(exc))
    if config.flush_denormals:
        denormals.request()  # OpenVINO flushes its own workers (CPU_DENORMALS_OPTIMIZATION); runners flush theirs
    return session, SessionStatus(requested, (OPENVINO,), backend="openvino", device=session.device,
                                  precision=session.precision)


def _downgrade(path, config: SessionConfig, requested: tuple[str, ...], reason: str):
    """The graph on onnxruntime's CPU provider instead of OpenVINO: allowed by the caller, logged, recorded."""
    session, status = open_session(path, dataclasses.replace(config, providers=("cpu",)))
    reason = f"requested {list(requested)}, but the session runs on onnxruntime {list(status.in_use)}: {reason}"
    log.warning("backend downgrade for %s: %s", path, reason)
    return session, dataclasses.replace(status, requested=requested, downgraded=True, reason=reason)
