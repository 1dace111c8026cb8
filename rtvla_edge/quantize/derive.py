"""A derived bundle on disk: the fp32 bundle's contract with each graph at its own precision.

    write_derived(fp32, directory, per_graph, make_graph)
        the fp32 bundle's extras (tokenizer, vocabulary) copied; per graph, make_graph writes the
        graph file and returns its recipe; metadata, manifest entries, binding and hashes as a
        bundle needs them

Both a gated derivation (quantize.bundle) and auto's ungated candidates (quantize.auto) are
written here, so a candidate is a bundle whose graphs the final build can reuse as they are.
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path
from typing import Callable

from rtvla_edge.core.errors import ExportError
from rtvla_edge.core.paths import sha256_file
from rtvla_edge.exporters.manifest import PARITY_NAME, write_manifest
from rtvla_edge.quantize.calibration import Calibration
from rtvla_edge.quantize.convert import describe_graph, set_precision_metadata
from rtvla_edge.quantize.precision import GRAPHS
from rtvla_edge.runtime.binding import bind_graphs
from rtvla_edge.runtime.gated_targets import GATED_ON
from rtvla_edge.runtime.manifest import MANIFEST_NAME, Bundle


def write_derived(fp32: Bundle, directory: Path, per_graph: dict[str, str],
                  make_graph: Callable[[str, str, Path], dict], calibration: Calibration, **fields) -> dict:
    """Write every graph of `fp32` at `per_graph`'s precision into `directory` and return its manifest
    (written, bound, hashed; `parity` None). make_graph(graph, precision, destination) -> recipe;
    `fields` are further top-level manifest fields (precision, target, created; parity to preset it)."""
    manifest = copy.deepcopy(fp32.manifest)
    manifest.pop(GATED_ON, None)  # a source's target verdicts judged its graphs, not these
    copy_extras(fp32, directory)
    for graph in GRAPHS:
        entry = manifest["graphs"][graph]
        if entry.get("external_data"):
            raise ExportError(f"graph {graph}: external data is not supported by the precision passes")
        precision = per_graph[graph]
        recipe = make_graph(graph, precision, directory / entry["file"])
        set_precision_metadata(directory / entry["file"], precision)  # drops the fp32 manifest's digest
        describe_graph(entry, precision, recipe)
        if graph == "driving" and precision == "int8":
            entry["calibration"] = calibration.source()
    manifest.update({"graph_precisions": dict(per_graph), "derived_from": derived_from(fp32), "files": {}, "parity": None,
                     **fields})
    bind_graphs(directory, manifest)
    write_manifest(directory, manifest)
    return manifest


def derived_from(fp32: Bundle) -> dict:
    """What a reduced bundle's manifest records of the fp32 bundle it was derived from."""
    return {"precision": "fp32", "manifest_sha256": sha256_file(fp32.root / MANIFEST_NAME),
            "created": fp32.manifest.get("created")}


def copy_extras(fp32: Bundle, directory: Path) -> None:
    """The fp32 bundle's files other than its graphs and fp32 reports (the tokenizer) into `directory`."""
    graphs = {g["file"] for g in fp32.manifest["graphs"].values()}
    for name in fp32.manifest["files"]:
        if name not in graphs and name != PARITY_NAME and not name.startswith("reports/"):
            (directory / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(fp32.root / name, directory / name)
