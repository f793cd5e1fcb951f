"""Controllers by name, with option overrides: the one factory behind ``compare``, ``run`` and ``sweep``.

Names: ``nmpc`` (corrected profile, SQP solver), ``nmpc-seed`` (seed profile, IPOPT),
``zero`` (every robot's action is zero: the reference a learned policy must beat),
``nmpc-noconsensus`` (``nmpc`` on the scenario without a graph: A = 0 and every b_i = 1, for the env
and the controller alike, the tables' metric graph kept), ``dlpc`` (Riccati initial weights, learning
online), ``dlpc-family`` (learning online from the shipped general weights, trained on a family of
teams with in-degree up to 8), ``dlpc-family-frozen`` (those weights, frozen), ``dlpc-pretrained``
(learning online from the shipped case-3 weights), ``dlpc-frozen`` (the
shipped weights, frozen), ``dlpc:PATH`` (learning online from a checkpoint), ``ppo:PATH`` (a trained
PPO model) and ``py:MODULE:ATTR`` (any factory ``f(scenario, plant, env, **options) -> policy``).
PATH may also be a folder written by ``formation-train``: its ``checkpoint.dlpc`` (DLPC), its
``best_model.zip`` or, for a family, ``<plant>/best_model.zip`` (PPO).

Options override a controller's defaults: for the NMPCs the keyword arguments of
:class:`~controllers.ConsensusNMPC` (fields of :class:`~controllers.config.NMPCConfig`, ``profile``,
``solver``, whose former value ``"fast"`` is read as ``"sqp"`` with a ``DeprecationWarning``;
``formation`` / ``tracking`` as tables of weight fields); for the DLPCs ``weights``,
``online``, ``backend``, ``max_restarts`` and any :class:`~baselines.dlpc.config.DLPCConfig` field; for
PPO ``deterministic``. Unknown options raise ``ValueError`` naming them.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import scipy.sparse as sp

from formation_env import FormationEnv, Scenario

__all__ = ["CONTROLLERS", "PREFIXES", "unsupported",
           "check_controller", "controller_kind", "dlpc_checkpoint", "env_scenario",
           "make_controller", "no_consensus", "solver_counters", "zero_policy"]

CONTROLLERS: tuple[str, ...] = ("nmpc", "nmpc-seed", "nmpc-noconsensus", "dlpc", "dlpc-pretrained", "dlpc-frozen",
                                 "dlpc-family", "dlpc-family-frozen", "zero")
"""Registered controller names (see the module docstring)."""
PREFIXES: tuple[str, ...] = ("dlpc:", "ppo:", "py:")
"""Name prefixes that take a path (``dlpc:``, ``ppo:``) or an import path (``py:``)."""

_NMPC: Mapping[str, tuple[str, str]] = MappingProxyType({
    "nmpc": ("corrected", "sqp"), "nmpc-seed": ("seed", "ipopt"), "nmpc-noconsensus": ("corrected", "sqp")})
_DLPC_KWARGS = ("weights", "online", "backend", "max_restarts", "robot_barrier", "robot_margin", "robot_range")
_PPO_KWARGS = ("deterministic",)


def _known_names() -> str:
    return f"{', '.join(CONTROLLERS)}, dlpc:PATH, ppo:PATH or py:MODULE:ATTR"


def controller_kind(name: str) -> str:
    if not isinstance(name, str):
        raise ValueError(f"controller name must be a string, got {name!r}")
    if name in _NMPC:
        return "nmpc"
    if name == "zero":
        return "zero"
    if name.startswith("dlpc"):
        if name in CONTROLLERS or (name.startswith("dlpc:") and len(name) > 5):
            return "dlpc"
    for prefix in ("ppo:", "py:"):
        if name.startswith(prefix):
            if len(name) == len(prefix):
                what = "path" if prefix == "ppo:" else "MODULE:ATTR"
                raise ValueError(f"controller {name!r}: {prefix[:-1]}: needs a {what}")
            return prefix[:-1]
    raise ValueError(f"unknown controller {name!r}; choose from {_known_names()}")


def unsupported(name: str, scenario: Scenario) -> str | None:
    """Why controller ``name`` cannot run ``scenario`` (None: it can): neither DLPC's team learner nor a
    PPO policy takes robots of different parameters or bounds."""
    kind = controller_kind(name)
    if kind in ("dlpc", "ppo") and scenario.heterogeneous:
        return f"{kind.upper()} takes a team of identical robots (one set of parameters and bounds)"
    return None


def no_consensus(scenario: Scenario) -> Scenario:
    """The scenario without a communication graph: A = 0, every b_i = 1 (each robot tracks the leader
    alone); the tables' metric graph is kept, so the formation metric is the same as the scenario's."""
    return scenario.with_(adjacency=sp.csr_matrix((scenario.n, scenario.n)), leader_gains=np.ones(scenario.n),
                          metric_adjacency=scenario.metric_adjacency)


def env_scenario(name: str, scenario: Scenario) -> Scenario:
    """The scenario the env runs for controller ``name`` (:func:`no_consensus` for ``nmpc-noconsensus``)."""
    return no_consensus(scenario) if name == "nmpc-noconsensus" else scenario


def _split_nmpc(name: str, options: Mapping[str, Any]) -> tuple[str, str, dict[str, Any]]:
    """``(profile, solver, other options)``; a former solver name is replaced by its new one (warned)."""
    from controllers.config import resolve_solver

    profile, solver = _NMPC[name]
    rest = dict(options)
    return rest.pop("profile", profile), resolve_solver(rest.pop("solver", solver), stacklevel=3), rest


def _split_dlpc(options: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    from baselines.dlpc import DLPCConfig

    fields = {f.name for f in dataclasses.fields(DLPCConfig) if f.init}
    unknown = sorted(set(options) - fields - set(_DLPC_KWARGS))
    if unknown:
        raise ValueError(f"unknown DLPC option(s) {unknown}; known: {sorted(fields | set(_DLPC_KWARGS))}")
    kwargs = {k: v for k, v in options.items() if k in _DLPC_KWARGS}
    return kwargs, {k: v for k, v in options.items() if k in fields}


def _factory(name: str) -> Callable[..., Any]:
    target = name[3:]
    module, _, attr = target.partition(":")
    if not module or not attr:
        raise ValueError(f"controller {name!r}: expected py:MODULE:ATTR, e.g. py:mypkg.policies:make_policy")
    try:
        obj = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"controller {name!r}: cannot import {attr!r} from {module!r} ({exc})") from exc
    if not callable(obj):
        raise ValueError(f"controller {name!r}: {target} is not callable")
    return obj


def check_controller(name: str, options: Mapping[str, Any] | None = None) -> None:
    """Validate a controller name and its options without building the controller (cheap).

    Raises ``ValueError`` naming the unknown controller or the offending option.
    """
    options = dict(options or {})
    kind = controller_kind(name)
    try:
        if kind == "nmpc":
            from controllers import NMPCConfig

            profile, solver, rest = _split_nmpc(name, options)
            for plant in ("dynamic", "kinematic"):
                NMPCConfig.build(plant, profile=profile, solver=solver, **rest)
        elif kind == "dlpc":
            from baselines.dlpc import DLPCConfig

            kwargs, cfg = _split_dlpc(options)
            if "online" in kwargs and not isinstance(kwargs["online"], bool):
                raise ValueError(f"online must be true or false, got {kwargs['online']!r}")
            if "backend" in kwargs:
                from baselines.dlpc.learner import check_backend

                check_backend(kwargs["backend"])
            DLPCConfig().with_(**cfg)
        elif kind == "zero":
            if options:
                raise ValueError(f"the zero controller takes no options, got {sorted(options)}")
        elif kind == "ppo":
            unknown = sorted(set(options) - set(_PPO_KWARGS))
            if unknown:
                raise ValueError(f"unknown PPO option(s) {unknown}; known: {list(_PPO_KWARGS)}")
        else:
            _factory(name)
    except TypeError as exc:  # NMPCConfig.build reports unknown options as TypeError
        raise ValueError(str(exc)) from exc


def make_controller(name: str, scenario: Scenario, plant: str, env: FormationEnv,
                    options: Mapping[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
    """The policy for a controller name and the parameters it runs with (recorded in results).

    ``scenario`` is the family's scenario (``nmpc-noconsensus`` turns it into :func:`no_consensus`
    itself); ``env`` is the env the policy will act in (PPO checks its spaces against it).
    """
    options = dict(options or {})
    check_controller(name, options)
    kind = controller_kind(name)
    if kind == "nmpc":
        from controllers import ConsensusNMPC

        profile, solver, rest = _split_nmpc(name, options)
        policy = ConsensusNMPC(env_scenario(name, scenario), profile=profile, solver=solver, plant=plant,
                               **_layout_of(env), **rest)
        return policy, {"profile": profile, "solver": solver, "consensus": name != "nmpc-noconsensus", **rest}
    if kind == "dlpc":
        from baselines.dlpc import PRETRAINED_CASE3, PRETRAINED_FAMILY, DLPCController

        kwargs, cfg = _split_dlpc(options)
        if name.startswith("dlpc:"):
            kwargs.setdefault("weights", dlpc_checkpoint(name[5:]))
        elif name != "dlpc":
            kwargs.setdefault("weights", PRETRAINED_FAMILY if name.startswith("dlpc-family") else PRETRAINED_CASE3)
            kwargs.setdefault("online", name in ("dlpc-pretrained", "dlpc-family"))
        if "weights" in kwargs:
            kwargs["weights"] = dlpc_checkpoint(kwargs["weights"])
        if "weights" in kwargs and not Path(kwargs["weights"]).is_file():
            raise ValueError(f"controller {name!r}: no DLPC checkpoint at {kwargs['weights']}")
        layout = _layout_of(env)
        policy = DLPCController(scenario, plant=plant, **layout, **kwargs)
        if cfg:  # hyperparameters over the checkpoint's (or the defaults): rebuild with that config
            policy = DLPCController(scenario, plant=plant, config=policy.config.with_(**cfg), **layout, **kwargs)
        weights = kwargs.get("weights")
        label = f"initial ({policy.config.init})" if weights is None else \
            {Path(PRETRAINED_CASE3): "pretrained case3", Path(PRETRAINED_FAMILY): "pretrained family"}.get(
                Path(weights), str(weights))
        return policy, {"weights": label, "online": policy.online, **cfg,
                        **{k: v for k, v in kwargs.items() if k not in ("weights", "online")}}
    if kind == "zero":
        return zero_policy, {}
    if kind == "ppo":
        from baselines.ppo import PPOPolicy

        path = name[4:]
        if not Path(path).exists() and not Path(path).with_suffix(".zip").is_file():
            raise ValueError(f"controller {name!r}: no PPO model at {path}")
        return PPOPolicy.load(path, env=env, **options), {"model": path, **options}
    policy = _factory(name)(scenario, plant, env, **options)
    if not callable(getattr(policy, "act", None)) and not callable(policy):
        raise ValueError(f"controller {name!r}: the factory returned {type(policy).__name__}, not a policy "
                         "(callable or with act(observations))")
    return policy, {"factory": name[3:], **options}


def _layout_of(env: FormationEnv) -> dict[str, int]:
    """The env's observation slots, as the model-based controllers take them."""
    lay = env.layout
    return {"max_neighbours": lay.neighbours, "obstacle_slots": lay.obstacles, "nearby_slots": lay.nearby}


def zero_policy(observations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every robot's action is zero (standing still on the kinematic plant, no torque on the dynamic one)."""
    return {a: np.zeros(2, dtype=np.float32) for a in observations}


def dlpc_checkpoint(path: str | Path) -> Path:
    """The checkpoint file that ``dlpc:PATH`` names: PATH itself, or a training folder's ``checkpoint.dlpc``."""
    from baselines.dlpc.family import CHECKPOINT

    p = Path(path)
    if p.is_dir():
        if not (p / CHECKPOINT).is_file():
            raise ValueError(f"DLPC training folder {p} has no {CHECKPOINT}")
        return p / CHECKPOINT
    return p


def solver_counters(policy: Any) -> dict[str, int]:
    """``solves``, ``failures``, ``rescues``, ``fallbacks`` and ``waits`` of an episode, from the
    policy's ``statistics()`` (zeros for a policy without one).

    NMPC: layer solves (formation, and tracking on the dynamic plant), failed solves, SQP solves
    rescued by IPOPT, fallback actions used, robot-steps held still with nothing heard yet. DLPC:
    robot-steps, sweep failures (retries and re-initialisations), re-initialisations as fallbacks.
    """
    stats = getattr(policy, "statistics", None)
    s = stats() if callable(stats) else {}
    if "solves" in s:  # the NMPC
        return {"solves": int(s["solves"]), "failures": int(s["failures"]), "rescues": int(s["rescues"]),
                "fallbacks": int(sum(s["fallbacks"].values())), "waits": int(s.get("waits", 0))}
    if "retries" in s:  # DLPC
        reinit = int(s.get("reinitialisations", 0))
        n = len(getattr(policy, "scenario").agents) if hasattr(policy, "scenario") else 1
        return {"solves": int(s.get("steps", 0)) * n, "failures": int(s["retries"]) + reinit, "rescues": 0,
                "fallbacks": reinit, "waits": 0}
    return {"solves": 0, "failures": int(s.get("failures", 0)), "rescues": int(s.get("rescues", 0)),
            "fallbacks": 0, "waits": 0}
