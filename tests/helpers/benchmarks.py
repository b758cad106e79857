"""Import a script of benchmarks/ (a folder of scripts, not a package) as a module, for the tests of its
pure parts: the folder goes on sys.path, as it is when one of its scripts runs, and the script is imported."""
import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_benchmark(name: str):
    """benchmarks/NAME.py as a module (its sibling imports resolve as when it runs)."""
    folder = str(ROOT / "benchmarks")
    if folder not in sys.path:
        sys.path.append(folder)
    return importlib.import_module(name)
