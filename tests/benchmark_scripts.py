"""Loads a benchmarks/ script as a module by its path, so that a test can call its main()
in-process: the scripts are no package, and loading one by path leaves sys.path alone."""

import importlib.util
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(relative: str):
    """The module of benchmarks/<relative> (e.g. "safelibero_sweep.py"), loaded once."""
    name = "benchmark_script_" + relative.removesuffix(".py").replace("/", "_")
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / relative)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up while it executes
        spec.loader.exec_module(module)
    return sys.modules[name]
