"""Importing a driver of ``experiments/`` (not a package) as a module, as when it is run there."""

import importlib.util
import pathlib
import sys

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def load_experiment(name: str):
    """``experiments/<name>.py`` as module ``name``: ``experiments/`` goes on ``sys.path`` (the
    drivers import ``common`` and each other) and the module into ``sys.modules`` (dataclasses
    look their module up there)."""
    if str(EXPERIMENTS) not in sys.path:
        sys.path.insert(0, str(EXPERIMENTS))
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
