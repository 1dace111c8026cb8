"""Graphs exported in a forked child (`exporters.side_by_side`): the child's file and spec arrive
here, and a failure there is an ExportError here, with the child's reason."""

from __future__ import annotations

import onnx
import pytest
import torch
from torch import nn

from rtvla_edge.core.errors import ExportError
from rtvla_edge.exporters.onnx_graph import GraphSpec, TensorSpec
from rtvla_edge.exporters.side_by_side import ForkedExport


class Double(nn.Module):
    def forward(self, x):
        return x * 2


class Refuses(nn.Module):
    def forward(self, x):
        if x.sum() > 0:  # data-dependent control flow: torch.export refuses it
            return x
        return -x


def spec(name: str) -> GraphSpec:
    return GraphSpec(name, f"{name}.onnx", inputs=[TensorSpec("x", "float32", ("batch", 3))],
                     outputs=[TensorSpec("y", "float32", ("batch", 3))], metadata={"kept": 1})


def test_child_writes_the_graph_and_returns_its_spec(tmp_path):
    job = (Double(), spec("double"), (torch.ones(2, 3),))
    child = ForkedExport([job], tmp_path, 18, {"rtvla_edge.test": "yes"})
    child.join()
    child.kill()  # after join: nothing left to stop
    model = onnx.load(tmp_path / "double.onnx")
    assert {p.key: p.value for p in model.metadata_props} == {"rtvla_edge.test": "yes", "rtvla_edge.graph": "double"}
    assert job[1].external_data == [] and job[1].metadata == {"kept": 1}


def test_a_failure_in_the_child_is_an_export_error_naming_the_graph(tmp_path):
    child = ForkedExport([(Refuses(), spec("refuses"), (torch.ones(2, 3),))], tmp_path, 18, {})
    with pytest.raises(ExportError, match=r"^graph\(s\) refuses.onnx: exported in a child process, which failed: "
                                          r"graph refuses: torch.onnx.export failed: "):
        child.join()


def test_kill_stops_a_running_child(tmp_path):
    child = ForkedExport([(Double(), spec("double"), (torch.ones(2, 3),))], tmp_path, 18, {})
    child.kill()
    assert child.pid is None
