"""Compatibility patches that let safety-gymnasium 1.0.0 run on Python 3.11, gymnasium 1.x, mujoco 3+/4 and numpy 2.4.

safety-gymnasium's only release pins gymnasium 0.28.1, mujoco 2.3.3 and pygame 2.1.0 and does not import on Python
3.11 with any gymnasium. Installed with ``--no-deps`` (see ``scripts/install_safety_gymnasium.sh``) it works once
the breakages below are patched. :func:`import_safety_gymnasium` applies them, imports the package and undoes what
does not have to outlive the import; it runs only when a car task is made, and again in every worker process
(collectors spawn) because it is called from the env factory.

We never call ``safety_gymnasium.make``: its ``make`` builds gymnasium 0.x ``EnvSpec`` objects (with
``apply_api_compatibility`` / ``autoreset``, ``utils/registration.py:140, 162-171, 213``) that gymnasium 1.x no
longer has, and its time-limit, vector and normalisation wrappers target the old API. We build the task's
``Builder`` from the registered entry point instead, and TorchRL's transforms supply the time limit and the rest.
Each patch is one function below, with the breakage it fixes.
"""

from __future__ import annotations

import builtins
import contextlib
import dataclasses
import functools
import importlib
import sys
import types

import numpy as np

__all__ = ["import_safety_gymnasium"]


def _moved_gymnasium_wrappers() -> dict[str, types.ModuleType]:
    """gymnasium 1.x moved ``gymnasium.wrappers.{compatibility, autoreset, env_checker, normalize, time_limit}``;
    safety-gymnasium imports names from those modules at import time. Temporary modules re-export the names from
    where they live now (``EnvCompatibility`` is gone for good: a placeholder that refuses to be used, for the old
    step API that no Safety-Gymnasium task needs)."""
    import gymnasium.wrappers as wrappers
    from gymnasium.wrappers.utils import RunningMeanStd

    class EnvCompatibility:  # noqa: D401 - a placeholder
        def __init__(self, *args, **kwargs):
            raise NotImplementedError("gymnasium 1.x has no EnvCompatibility (old step API); not supported here.")

    contents = {
        "compatibility": {"EnvCompatibility": EnvCompatibility},
        "autoreset": {"AutoResetWrapper": wrappers.Autoreset},
        "env_checker": {"PassiveEnvChecker": wrappers.PassiveEnvChecker},
        "normalize": {
            "NormalizeObservation": wrappers.NormalizeObservation,
            "NormalizeReward": wrappers.NormalizeReward,
            "RunningMeanStd": RunningMeanStd,
        },
        "time_limit": {"TimeLimit": wrappers.TimeLimit},
    }
    modules = {}
    for name, names in contents.items():
        module = types.ModuleType(f"gymnasium.wrappers.{name}")
        module.__dict__.update(names)
        modules[module.__name__] = module
    return modules


def _multi_agent_stub() -> dict[str, types.ModuleType]:
    """safety-gymnasium imports its multi-agent MuJoCo tasks at package import, and they import
    ``gymnasium_robotics`` (whose release needs numpy < 1.24). A stub module stands in for the multi-agent tasks;
    calling it says why."""

    def make_ma(*args, **kwargs):
        raise NotImplementedError("safety-gymnasium's multi-agent tasks need gymnasium_robotics; not supported here.")

    module = types.ModuleType("safety_gymnasium.tasks.safe_multi_agent.safe_mujoco_multi")
    module.make_ma = make_ma
    return {module.__name__: module}


@contextlib.contextmanager
def _ndarray_dataclass_defaults():
    """Python 3.11 dataclasses reject unhashable defaults, and many asset classes of safety-gymnasium use ndarray
    defaults (e.g. ``assets/geoms/apples.py``). While the package imports, an ndarray default becomes a
    ``default_factory`` returning a copy of it (which is what the classes meant)."""
    original = dataclasses._get_field

    def get_field(cls, name, annotation, *args, **kwargs):
        default = cls.__dict__.get(name, dataclasses.MISSING)
        if isinstance(default, np.ndarray):
            setattr(cls, name, dataclasses.field(default_factory=functools.partial(np.array, default)))
        return original(cls, name, annotation, *args, **kwargs)

    dataclasses._get_field = get_field
    try:
        yield
    finally:
        dataclasses._get_field = original


def _scalar(convert):
    @functools.wraps(convert)
    def to_scalar(value, *args):
        if isinstance(value, np.ndarray) and value.size == 1 and not args:
            value = value.item()
        return convert(value, *args)

    return to_scalar


def _size_one_array_conversions(module: types.ModuleType) -> None:
    """numpy >= 2.4 refuses ``int()`` / ``float()`` of a size-1 array with dimensions (numpy 2.3 only warned).
    ``bases/base_agent.py`` does both: ``float(self.get_sensor(...))`` on sensor readings (line 419), and at line 255
    it hands a sensor's ``objid`` (an int32 array of size 1) to ``MjModel.jnt``, which converts it with ``int()``.
    Module-level ``int`` / ``float`` in that module only, converting such arrays through ``.item()`` (the builtins
    otherwise), and ``_init_jnt_sensors`` sees the model through a view whose ``jnt`` does the same."""
    module.int = _scalar(builtins.int)
    module.float = _scalar(builtins.float)
    agent = module.BaseAgent
    original = agent._init_jnt_sensors

    @functools.wraps(original)
    def init_joint_sensors(self):
        model = self.engine.model
        self.engine.model = _ScalarIndexedModel(model)
        try:
            original(self)
        finally:
            self.engine.model = model

    agent._init_jnt_sensors = init_joint_sensors


class _ScalarIndexedModel:
    """An ``MjModel`` view whose ``jnt`` accepts a size-1 array as an index."""

    def __init__(self, model) -> None:
        self._model = model

    def __getattr__(self, name):
        return getattr(self._model, name)

    def jnt(self, index):
        return self._model.jnt(index.item() if isinstance(index, np.ndarray) else index)


@functools.cache
def import_safety_gymnasium() -> types.ModuleType:
    """Import safety-gymnasium with the patches applied; the same module on later calls.

    Raises:
        ImportError: if safety-gymnasium is not installed, with the install command.
    """
    if importlib.util.find_spec("safety_gymnasium") is None:
        raise ImportError(
            "the Safety-Gymnasium car tasks need safety-gymnasium 1.0.0, installed without its dependencies: "
            "bash scripts/install_safety_gymnasium.sh  (or: pip install --no-deps safety-gymnasium==1.0.0 "
            "xmltodict pyyaml)"
        )
    temporary = {**_moved_gymnasium_wrappers(), **_multi_agent_stub()}
    added = [name for name in temporary if name not in sys.modules]
    sys.modules.update({name: temporary[name] for name in added})
    try:
        with _ndarray_dataclass_defaults():
            package = importlib.import_module("safety_gymnasium")
            # The tasks (and their asset dataclasses) load with the builder, not with the package.
            importlib.import_module("safety_gymnasium.builder")
    finally:
        for name in added:
            if name.startswith("gymnasium."):
                sys.modules.pop(name, None)
    _size_one_array_conversions(importlib.import_module("safety_gymnasium.bases.base_agent"))
    return package


def make_safety_gymnasium_task(task_id: str):
    """The bare task (a ``safety_gymnasium.builder.Builder``) of a registered id, e.g. ``"SafetyCarGoal1-v0"``:
    no time limit and no gymnasium wrappers (TorchRL's transforms replace them)."""
    import gymnasium

    import_safety_gymnasium()
    spec = gymnasium.envs.registry[task_id]
    creator = gymnasium.envs.registration.load_env_creator(spec.entry_point)
    return creator(**spec.kwargs)
