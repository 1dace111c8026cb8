"""Import timm's real `Eva` without torchvision.

PyPI's torchvision does not load beside the CPU torch 2.13.0 wheel this project pins, and timm only
needs it for data transforms and datasets, never for model code. A finder serves empty stand-in
modules for `torchvision.*` so `timm.models.eva` imports; any torchvision class a test actually
called would be an inert stub, and the EVA-02 forward calls none.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
import types


class _StubModule(types.ModuleType):
    def __getattr__(self, name):
        # InterpolationMode must fail to import: timm then takes its PIL fallback branch.
        if name.startswith("__") or name == "InterpolationMode":
            raise AttributeError(name)
        value = type(name, (), {"__init__": lambda self, *args, **kwargs: None})
        setattr(self, name, value)
        return value


class _TorchvisionStubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path, target=None):
        if fullname == "torchvision" or fullname.startswith("torchvision."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        pass


def import_timm_eva():
    """timm's `Eva` class, or None when timm is not installed."""
    try:
        import timm  # noqa: F401
    except ModuleNotFoundError as exc:
        if exc.name == "timm":
            return None
        if exc.name != "torchvision" and not (exc.name or "").startswith("torchvision"):
            raise
    except ImportError:
        pass
    finder = _TorchvisionStubFinder()
    sys.meta_path.insert(0, finder)
    try:
        for name in [m for m in sys.modules if m == "timm" or m.startswith("timm.")]:
            del sys.modules[name]  # a half-imported timm from the first attempt
        from timm.models.eva import Eva
    finally:
        # Leave no stand-in behind: torch.onnx probes for torchvision and must see it absent.
        sys.meta_path.remove(finder)
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
    return Eva
