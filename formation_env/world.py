"""The scenario's models of an imperfect world, read from tables (TOML, env options, sweep grids).

Every model is off (None) by default: ``comms`` (:class:`~formation_env.comms.CommsModel`),
``sensing`` (:class:`~formation_env.sensing.SensingModel`), ``disturbance``
(:class:`~formation_env.disturbance.Disturbance`) and ``motor``
(:class:`~formation_env.motor.MotorModel`). :func:`world_model` builds one from a table of its
fields (unknown keys are errors that name them); :func:`world_table` gives a model's table back.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from types import MappingProxyType
from typing import Any

from .comms import CommsModel
from .disturbance import Disturbance
from .motor import MotorModel
from .sensing import SensingModel

__all__ = ["WORLD_MODELS", "world_model", "world_table"]

WORLD_MODELS: Mapping[str, type] = MappingProxyType({"comms": CommsModel, "sensing": SensingModel,
                                                     "disturbance": Disturbance, "motor": MotorModel})
"""Each model's name (the scenario field and the TOML table) and its class."""


def world_model(name: str, value: Any, where: str | None = None) -> Any:
    """The model ``name`` from ``value``: None, an instance, or a table (mapping) of its fields.

    Lists become tuples. Raises ``ValueError`` naming ``where`` (default ``[name]``) for an unknown
    model, an unknown key or a value the model refuses.
    """
    if name not in WORLD_MODELS:
        raise ValueError(f"unknown world model {name!r}; known: {', '.join(WORLD_MODELS)}")
    cls = WORLD_MODELS[name]
    where = where or f"[{name}]"
    if value is None or isinstance(value, cls):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"{where} must be a table of {cls.__name__} fields (or None), got {value!r}")
    known = [f.name for f in fields(cls)]
    unknown = [k for k in value if k not in known]
    if unknown:
        raise ValueError(f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in "
                         f"{where}; known: {', '.join(known)}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"{where}: {exc}") from None


def world_table(model: Any) -> dict[str, Any]:
    """The fields of ``model`` that differ from its defaults, tuples as lists (a TOML table)."""
    default = type(model)()
    out = {}
    for f in fields(model):
        value = getattr(model, f.name)
        if value != getattr(default, f.name):
            out[f.name] = list(value) if isinstance(value, tuple) else value
    return out
