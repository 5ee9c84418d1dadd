"""Import a script of benchmarks/ as a module, for the tests of its functions."""

import importlib.util
import os

BENCHMARKS = os.path.join(os.path.dirname(__file__), "..", "benchmarks")


def load_benchmark_script(filename: str, module_name: str):
    """``benchmarks/<filename>`` imported as ``module_name``."""
    spec = importlib.util.spec_from_file_location(module_name, os.path.join(BENCHMARKS, filename))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
