"""torch module -> one verified ONNX file: dynamo export, named symbolic dims, external data, checker.

Every graph family (student, teacher) describes its graphs as `GraphSpec`s and calls
`export_graph`; nothing here knows about driving or language.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import onnx
import torch
from torch.export import Dim

from rtvla_edge.core.errors import ExportError
from rtvla_edge.exporters.passes import PASS_RECORDS

# Weights above this go to an external data file: protobuf cannot serialise a message over 2 GiB,
# and below that a full onnx.checker pass over an in-protobuf graph parses every weight (InternViT's
# 1.2 GB prefix: 15.4 s to save and check in-protobuf, ~4 s as external data; benchmarks/teacher_export.py).
EXTERNAL_DATA_THRESHOLD = 1_000_000_000


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output as the manifest records it. Symbolic dims are strings."""

    name: str
    dtype: str
    shape: tuple
    unit: str = ""
    frame: str = ""
    description: str = ""

    def to_json(self) -> dict:
        data = asdict(self)
        data["shape"] = list(self.shape)
        return data


@dataclass
class GraphSpec:
    name: str  # "driving", "resampler", "decoder", ...
    file: str
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    metadata: dict = field(default_factory=dict)  # extra facts (layers, kv heads, ...) for the manifest
    external_data: list[str] = field(default_factory=list)  # filled in by export_graph

    def to_json(self) -> dict:
        return {
            "file": self.file,
            "external_data": list(self.external_data),
            "inputs": [t.to_json() for t in self.inputs],
            "outputs": [t.to_json() for t in self.outputs],
            **self.metadata,
        }


def dynamic_shapes_for(spec: GraphSpec, arg_names: list[str]) -> dict:
    """torch.export dynamic shapes from the spec: every symbolic dim becomes Dim.DYNAMIC.

    Named `Dim`s would force us to declare the relations between them (total = past + new);
    DYNAMIC lets torch.export derive them, and `name_symbolic_dims` then writes the spec's names
    onto the ONNX graph's inputs and outputs.
    """
    by_name = {t.name: t for t in spec.inputs}
    shapes = {}
    for name in arg_names:
        dims = {i: Dim.DYNAMIC for i, d in enumerate(by_name[name].shape) if isinstance(d, str)}
        shapes[name] = dims or None
    return shapes


def name_symbolic_dims(model: onnx.ModelProto, spec: GraphSpec) -> None:
    """Replace torch.export's `s12`-style dim names on graph inputs/outputs with the spec's."""
    for values, specs in ((model.graph.input, spec.inputs), (model.graph.output, spec.outputs)):
        by_name = {t.name: t for t in specs}
        for value in values:
            if value.name not in by_name:
                raise ExportError(f"graph {spec.name}: ONNX has {value.name!r}, which the spec does not describe")
            wanted = by_name[value.name].shape
            dims = value.type.tensor_type.shape.dim
            if len(dims) != len(wanted):
                raise ExportError(f"graph {spec.name}: {value.name} has rank {len(dims)}, spec says {len(wanted)}")
            for dim, want in zip(dims, wanted):
                if isinstance(want, str):
                    dim.ClearField("dim_value")
                    dim.dim_param = want
                elif dim.dim_param:
                    # torch.export keeps e.g. the last-position slice as a symbolic `Max(...)` that
                    # always evaluates to the spec's constant; record the constant.
                    dim.ClearField("dim_param")
                    dim.dim_value = want
                elif dim.dim_value != want:
                    raise ExportError(
                        f"graph {spec.name}: {value.name} dim is {dim.dim_param or dim.dim_value}, spec says {want}"
                    )


def export_graph(module: torch.nn.Module, example_args: tuple, arg_names: list[str], spec: GraphSpec,
                 directory: Path, opset: int, metadata_props: dict[str, str], passes=()) -> Path:
    """Export `module(*example_args)` to `directory/spec.file` and check it (onnx.checker, full)."""
    dynamic = dynamic_shapes_for(spec, arg_names)
    with _quiet_exporter():
        try:
            program = torch.onnx.export(
                module.eval(), example_args, dynamo=True, opset_version=opset,
                input_names=arg_names, output_names=[t.name for t in spec.outputs],
                dynamic_shapes=_group_dynamic(dynamic, arg_names, module), optimize=True, verbose=False,
            )
        except Exception as exc:  # torch.export raises many unrelated types; all mean "no graph"
            raise ExportError(f"graph {spec.name}: torch.onnx.export failed: {type(exc).__name__}: {exc}") from exc
    model = program.model_proto
    name_symbolic_dims(model, spec)
    for graph_pass in passes:  # graph passes (exporters.passes): each rewrites `model` in place
        rewrites = graph_pass(model)
        spec.metadata.setdefault("graph_passes", []).append({"pass": graph_pass.__name__, "rewrites": rewrites,
                                                             **PASS_RECORDS.get(graph_pass.__name__, {})})
    return save_graph(model, spec, directory, metadata_props)


def save_graph(model: onnx.ModelProto, spec: GraphSpec, directory: Path, metadata_props: dict[str, str],
               checked: bool = True) -> Path:
    """Write `model` as `directory/spec.file` with the metadata props, its weights as external data
    when protobuf could not hold them (spec.external_data records the file), and check it
    (onnx.checker, full) unless `checked` is False: a graph in onnxruntime's contrib ops (a fused
    decoder's SimplifiedLayerNormalization sits in the default domain, where onnx has no such op)
    is proven by parity on onnxruntime instead."""
    path = directory / spec.file
    for key, value in metadata_props.items():
        model.metadata_props.add(key=key, value=value)
    size = sum(t.ByteSize() for t in model.graph.initializer)
    written = sorted({entry.value for t in model.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL
                      for entry in t.external_data if entry.key == "location"})
    if written:  # weights streamed out as the graph was built (exporters.fused_decoder): already beside it
        onnx.save_model(model, str(path))
        for data_name in written:
            (directory / data_name).chmod(path.stat().st_mode & 0o777)
        spec.external_data = written
    elif size > EXTERNAL_DATA_THRESHOLD:
        data_name = spec.file + ".data"
        onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=data_name, size_threshold=1024)
        # onnx creates the data file owner-only (0600); every file of a bundle should read alike.
        (directory / data_name).chmod(path.stat().st_mode & 0o777)
        spec.external_data = [data_name]
    else:
        onnx.save_model(model, str(path))
    if checked:
        try:
            onnx.checker.check_model(str(path), full_check=True)
        except onnx.checker.ValidationError as exc:
            raise ExportError(f"graph {spec.name}: onnx.checker rejected the exported graph: {exc}") from exc
    return path


def _group_dynamic(dynamic: dict, arg_names: list[str], module: torch.nn.Module):
    """torch.export wants dynamic shapes keyed by the forward's parameter names; a `*past` varargs
    parameter takes one tuple for all its tensors."""
    import inspect

    params = list(inspect.signature(module.forward).parameters.values())
    grouped, i = {}, 0
    for p in params:
        if p.kind is inspect.Parameter.VAR_POSITIONAL:
            grouped[p.name] = tuple(dynamic[n] for n in arg_names[i:])
            break
        grouped[p.name] = dynamic[arg_names[i]]
        i += 1
    return grouped


@contextlib.contextmanager
def _quiet_exporter():
    """torch.onnx prints progress to stdout and registry notes (e.g. "torchvision is not installed")
    to its loggers; our stdout is for results only, and those notes are not the user's concern."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)
