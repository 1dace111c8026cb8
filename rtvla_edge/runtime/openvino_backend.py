"""OpenVINO runtime sessions behind onnxruntime's InferenceSession interface, the part the runners use.

    open_openvino(path, sha256, options, threads, flush_denormals) -> OpenVINOSession
    OpenVINOSession   get_inputs, get_outputs, get_providers, run, io_binding, run_with_iobinding

The bundle's ONNX graphs are read by OpenVINO as they are (`Core.compile_model(path, "CPU", ...)`);
nothing is converted ahead of time. `openvino` is imported here on the first open only, so a
runtime without the extra still imports, and asking for it without it is a typed error that says
how to install it.

Options are explicit, never OpenVINO's defaults, because those move numbers silently: on a CPU
with bf16 units (AVX512-BF16 or AMX) its CPU plugin computes in bf16 unless told otherwise. The
session records the precision and device the compiled model reports, not the ones asked for.

Not covered: the KV decoder, which hands onnxruntime values from step to step (runtime/kv_decoder.py);
`session.open_graph` refuses it on this backend with a BackendUnsupportedError.
"""

from __future__ import annotations

import ctypes
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtvla_edge.core.errors import BackendUnavailableError, BackendUnsupportedError, ProviderError
from rtvla_edge.core.paths import cache_root

NAME = "OpenVINO"  # the provider name in SessionStatus.in_use and get_providers()
INSTALL = "pip install 'rtvla-edge[openvino]'"
PRECISIONS = ("f32", "bf16")  # INFERENCE_PRECISION_HINT values a target may ask for
DEFAULT_OPTIONS = {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}
# OpenVINO element types -> onnxruntime's type strings, so check_graph_io reads both backends alike.
ONNX_TYPES = {"f32": "tensor(float)", "f16": "tensor(float16)", "i64": "tensor(int64)", "i32": "tensor(int32)",
              "u8": "tensor(uint8)", "boolean": "tensor(bool)"}


def asked_options(openvino_options: dict) -> dict:
    """A target's [provider_options.openvino] over DEFAULT_OPTIONS, keys as OpenVINO spells them; a
    precision hint no gate covers is a ProviderError."""
    options = {**DEFAULT_OPTIONS, **{key.upper(): str(value) for key, value in openvino_options.items()}}
    if options["INFERENCE_PRECISION_HINT"] not in PRECISIONS:
        raise ProviderError(f"OpenVINO INFERENCE_PRECISION_HINT {options['INFERENCE_PRECISION_HINT']!r}: expected one "
                            f"of {list(PRECISIONS)}")
    return options


def precision_hint(provider_options: dict) -> str:
    """The INFERENCE_PRECISION_HINT that provider options ({"openvino": {...}}) ask for."""
    return asked_options(provider_options.get("openvino", {}))["INFERENCE_PRECISION_HINT"]


def import_openvino():
    """The `openvino` module, or a BackendUnavailableError naming what was asked and what was found."""
    try:
        import openvino
    except ImportError as exc:
        raise BackendUnavailableError(
            f"provider 'openvino' requested, but the openvino package cannot be imported by {sys.executable} "
            f"({type(exc).__name__}: {exc}); install it with {INSTALL}") from None
    return openvino


@dataclass(frozen=True)
class NodeArg:
    """A graph input or output as onnxruntime's NodeArg describes it: name, type string, shape
    (ints where fixed, "?" where dynamic; OpenVINO does not keep the dims' symbolic names)."""

    name: str
    type: str
    shape: list


def node_args(ports) -> list[NodeArg]:
    args = []
    for port in ports:
        element = port.get_element_type().get_type_name()
        shape = [d.get_length() if d.is_static else "?" for d in port.get_partial_shape()]
        args.append(NodeArg(port.any_name, ONNX_TYPES.get(element, element), shape))
    return args


def host_view(element_type, shape, pointer: int) -> np.ndarray:
    """A numpy view of host memory bound by address, as onnxruntime's IOBinding takes it: the caller
    keeps the memory alive while it is bound (the driving runner's lanes own their buffers)."""
    dtype = np.dtype(element_type)
    size = int(np.prod(shape)) * dtype.itemsize
    return np.frombuffer((ctypes.c_byte * size).from_address(pointer), dtype).reshape(shape)


class OpenVINOBinding:
    """onnxruntime's IOBinding for host buffers, on one OpenVINO infer request: the request reads its
    inputs from, and writes its outputs into, the bound memory (no copy either way)."""

    def __init__(self, openvino, request):
        self._openvino, self.request = openvino, request

    def bind_input(self, name, device_type, device_id, element_type, shape, buffer_ptr) -> None:
        self._bind(name, device_type, element_type, shape, buffer_ptr)

    def bind_output(self, name, device_type, device_id, element_type, shape, buffer_ptr) -> None:
        self._bind(name, device_type, element_type, shape, buffer_ptr)

    def _bind(self, name, device_type, element_type, shape, pointer) -> None:
        if device_type != "cpu":
            raise BackendUnsupportedError(f"OpenVINO binding: {name!r} bound to {device_type!r}; this backend "
                                          f"runs on the CPU and binds host memory only")
        array = host_view(element_type, tuple(shape), pointer)
        self.request.set_tensor(name, self._openvino.Tensor(array, shared_memory=True))


class OpenVINOSession:
    """One compiled graph. `run` is safe from many threads, as onnxruntime's is: each thread gets its
    own infer request (a request holds its tensors, so one request cannot serve two threads)."""

    def __init__(self, openvino, compiled, device: str, precision: str):
        self._openvino, self.compiled = openvino, compiled
        self.device, self.precision = device, precision  # as the compiled model reports them
        self._inputs, self._outputs = node_args(compiled.inputs), node_args(compiled.outputs)
        self._local = threading.local()

    def get_inputs(self) -> list[NodeArg]:
        return self._inputs

    def get_outputs(self) -> list[NodeArg]:
        return self._outputs

    def get_providers(self) -> list[str]:
        return [NAME]

    def run(self, output_names, feed: dict) -> list[np.ndarray]:
        request = getattr(self._local, "request", None)
        if request is None:
            request = self._local.request = self.compiled.create_infer_request()
        results = request.infer(feed)  # copies the outputs out (share_outputs=False), as onnxruntime returns fresh arrays
        names = output_names or [o.name for o in self._outputs]
        return [results[self.compiled.output(name)] for name in names]

    def io_binding(self) -> OpenVINOBinding:
        return OpenVINOBinding(self._openvino, self.compiled.create_infer_request())

    def run_with_iobinding(self, binding: OpenVINOBinding) -> None:
        binding.request.infer()


def compile_options(provider_options: dict, threads: int, flush_denormals: bool, sha256: str | None) -> dict:
    """OpenVINO CPU properties for one graph: the target's, over DEFAULT_OPTIONS, with threads,
    denormals and the compiled-model cache set by the runtime (the cache is one folder per graph
    sha256, under the target's CACHE_DIR or the project cache: a graph's blobs go with it; sha256
    None: not cached, for a graph compiled once, as the int8 search's candidates)."""
    options = asked_options(provider_options)
    options["INFERENCE_NUM_THREADS"] = str(threads)
    # OpenVINO's own worker threads; the runners still flush the threads that call them (runtime/denormals.py).
    options["CPU_DENORMALS_OPTIMIZATION"] = "YES" if flush_denormals else "NO"
    cache_dir = options.pop("CACHE_DIR", None)
    if sha256 is not None:
        options["CACHE_DIR"] = str(Path(cache_dir or cache_root() / "openvino") / sha256)
    return options


def open_openvino(path: Path, sha256: str | None, provider_options: dict, threads: int,
                  flush_denormals: bool) -> OpenVINOSession:
    """The graph compiled for OpenVINO's CPU plugin (cached under `sha256`, see compile_options). An op
    it cannot compile, or an option it refuses, is a BackendUnsupportedError naming the graph and
    OpenVINO's reason."""
    openvino = import_openvino()
    options = compile_options(provider_options, threads, flush_denormals, sha256)
    core = openvino.Core()
    try:
        compiled = core.compile_model(str(path), "CPU", options)
    except RuntimeError as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BackendUnsupportedError(f"{path}: OpenVINO {openvino.__version__} could not compile this graph on "
                                      f"its CPU plugin with {options}: {first_line}") from None
    device = f"CPU ({core.get_property('CPU', 'FULL_DEVICE_NAME')})"
    precision = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()  # what it compiled for
    return OpenVINOSession(openvino, compiled, device, precision)
