"""Sweep specs: a TOML file naming scenario families, controllers and episode seeds.

The format is documented in ``docs/sweeps.md``. Unknown keys are errors at every level, and every
error names the file and the key. :func:`load_spec` reads and validates a spec without building any
controller; :meth:`SweepSpec.runs` expands it into :class:`RunTask` s, one per (scenario, controller,
episode seed), each keyed by a content hash.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from formation_env import EnvConfig, Scenario, make_scenario, scenario_names
from formation_env.generator import check_generator_args, generate_scenario
from formation_env.numbers import check_choice, check_int, check_real
from formation_env.scenario_io import load_scenario, scenario_to_toml

from ..policies import check_controller, unsupported

__all__ = ["GRID_KEYS", "TRAINING_KEYS", "SPLITS", "TrainingSplit", "ControllerEntry", "ScenarioSource", "RunTask",
           "SweepSpec", "load_spec", "spec_from_toml", "digest"]

GRID_KEYS: tuple[str, ...] = ("n", "shape", "graph", "obstacles", "leader", "plant", "speed", "duration", "seed",
                              "dt", "spacing", "robot_radius", "obstacle_radius", "start_noise", "clear_by",
                              "loss_rate", "delay", "noise", "disturbance", "obstacle_speed", "mismatch",
                              "friction")
"""Keys of a ``[[grid]]`` table: the keyword arguments of :func:`formation_env.generator.generate_scenario`."""
_TOP_KEYS = ("name", "description", "seeds", "time_limit", "max_cycles", "env", "grid", "cases", "files",
             "controllers", "report", "training", "split")
TRAINING_KEYS: tuple[str, ...] = ("train_seeds", "test_seeds", "dev_seeds", "max_neighbours", "obstacle_slots",
                                  "seed", "dlpc", "ppo")
"""Keys of a family spec's ``[training]`` table (``dlpc`` and ``ppo``: the learners' own settings)."""
SPLITS: tuple[str, ...] = ("train", "dev", "test")
_CONTROLLER_KEYS = ("label", "name", "options")
_REPORT_KEYS = ("pairs",)
_ENV_KEYS = tuple(f.name for f in fields(EnvConfig))
DEFAULT_TIME_LIMIT = 600.0
"""Per-run time limit [s] when a spec gives none."""


def digest(payload: Any) -> str:
    """A short, stable content hash of a JSON-able value (sorted keys)."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:24]


def _freeze(value: Any) -> Any:
    if isinstance(value, Mapping):
        return tuple((k, _freeze(v)) for k, v in sorted(value.items()))
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _thaw(value: Any) -> Any:
    if isinstance(value, tuple) and all(isinstance(v, tuple) and len(v) == 2 and isinstance(v[0], str)
                                        for v in value) and value:
        return {k: _thaw(v) for k, v in value}
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


@dataclass(frozen=True)
class ControllerEntry:
    """A controller of the sweep: a label, a name as ``compare`` takes it, and option overrides.

    ``options`` are stored frozen (sorted key/value tuples); :attr:`options_dict` gives them back.
    """

    label: str
    name: str
    options: tuple = ()

    @property
    def options_dict(self) -> dict[str, Any]:
        """The option overrides as a dict (nested tables as dicts)."""
        return {k: _thaw(v) for k, v in self.options}

    @property
    def options_json(self) -> str:
        """The option overrides as JSON text (sorted keys)."""
        return json.dumps(self.options_dict, sort_keys=True)


@dataclass(frozen=True)
class ScenarioSource:
    """One scenario of the family and where it came from.

    Attributes
    ----------
    source : ``"grid"``, ``"case"`` or ``"file"``
    params : the generator's keyword arguments (grid), ``{"case": name}`` or ``{"file": path}``
    scenario : the scenario, or None when the generator refused these parameters
    error : the generator's message when it refused them
    """

    source: str
    params: tuple
    scenario: Scenario | None
    error: str | None = None

    @property
    def params_dict(self) -> dict[str, Any]:
        return dict(self.params)

    @property
    def key(self) -> str:
        """Content hash of the scenario (its TOML text), or of the parameters when it could not be built."""
        if self.scenario is None:
            return digest({"unbuilt": self.params_dict})
        return digest({"scenario": scenario_to_toml(self.scenario)})


@dataclass(frozen=True)
class RunTask:
    """One run of a sweep: a scenario, a controller, an episode seed.

    Attributes
    ----------
    key : content hash of (scenario, controller label, name and options, seed, env options,
        max_cycles, code version): the resume key
    scenario : the scenario source
    controller : the controller entry
    seed : episode seed (``env.reset(seed=...)``)
    time_limit : [s] for the run, building the controller included
    max_cycles : episode length cap (steps), None for the scenario's duration
    env : :class:`~formation_env.EnvConfig` options, frozen
    code_version : version of the code that runs it
    """

    key: str
    scenario: ScenarioSource
    controller: ControllerEntry
    seed: int
    time_limit: float
    max_cycles: int | None
    env: tuple
    code_version: str

    @property
    def cost(self) -> float:
        """A rough relative cost (robot-steps, ×3 for a dynamic-plant NMPC) to start long runs first."""
        sc = self.scenario.scenario
        if sc is None:
            return 0.0
        steps = min(sc.steps, self.max_cycles or sc.steps)
        heavy = 3.0 if sc.plant == "dynamic" and self.controller.name.startswith("nmpc") else 1.0
        return sc.n * steps * heavy


@dataclass(frozen=True)
class TrainingSplit:
    """The ``[training]`` table of a family spec: the generator seeds of each split and the settings.

    Attributes
    ----------
    train_seeds : generator seeds of the training split
    test_seeds : generator seeds of the test split (disjoint from the training seeds)
    max_neighbours : neighbour slots K of the learned policy (every team's in-degree must be ≤ K)
    obstacle_slots : obstacle slots M of the observations (training and the test sweep alike)
    seed : seed of the learners' draws
    dlpc : the DLPC learner's settings (fields of :class:`baselines.dlpc.family.FamilyConfig`), frozen
    ppo : the PPO learner's settings (fields of :class:`baselines.ppo.PPOConfig`), frozen
    dev_seeds : generator seeds of an optional development split (disjoint from both): teams of the
        same family to tune on, so that no choice is made on the test split (``formation-train --split dev``)
    """

    train_seeds: tuple[int, ...]
    test_seeds: tuple[int, ...]
    max_neighbours: int = 4
    obstacle_slots: int = 2
    seed: int = 0
    dlpc: tuple = ()
    ppo: tuple = ()
    dev_seeds: tuple[int, ...] = ()

    def seeds(self, split: str) -> tuple[int, ...]:
        """The generator seeds of ``split`` (``"train"``, ``"dev"`` or ``"test"``); ``ValueError`` for a
        development split the spec does not have."""
        check_choice("TrainingSplit.seeds", "split", split, SPLITS)
        if split == "dev" and not self.dev_seeds:
            raise ValueError("the family spec has no development split: add [training] dev_seeds")
        return {"train": self.train_seeds, "dev": self.dev_seeds, "test": self.test_seeds}[split]

    def learner(self, name: str) -> dict[str, Any]:
        """The settings of learner ``name`` (``"dlpc"`` or ``"ppo"``) as a dict."""
        return {k: _thaw(v) for k, v in getattr(self, name)}

    def to_dict(self) -> dict[str, Any]:
        return {"train_seeds": list(self.train_seeds), "test_seeds": list(self.test_seeds),
                **({"dev_seeds": list(self.dev_seeds)} if self.dev_seeds else {}),
                "max_neighbours": self.max_neighbours, "obstacle_slots": self.obstacle_slots, "seed": self.seed,
                "dlpc": self.learner("dlpc"), "ppo": self.learner("ppo")}


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec (see ``docs/sweeps.md``).

    Attributes
    ----------
    name : the sweep's name (default output directory ``out/sweeps/<name>``)
    description : free text
    seeds : episode seeds
    time_limit : per-run limit [s]
    max_cycles : optional cap on every episode's steps
    env : EnvConfig options of every run, frozen
    grids : generator grids, each a tuple of (key, values) with values a tuple
    cases : registered scenario names
    files : scenario TOML files (resolved against the spec's folder)
    controllers : the controllers, labels unique
    pairs : controller-label pairs compared in the report (default: every pair)
    source : where the spec came from (file name)
    text : the spec's TOML text
    training : the ``[training]`` table of a family spec (None for a plain sweep): its grids give
        no ``seed``, each split's generator seeds do, and a sweep of it runs the split ``split``
    split : the split a sweep of a family spec runs (``"test"``, the default, or ``"dev"``)
    """

    name: str
    description: str
    seeds: tuple[int, ...]
    time_limit: float
    max_cycles: int | None
    env: tuple
    grids: tuple[tuple[tuple[str, tuple], ...], ...]
    cases: tuple[str, ...]
    files: tuple[Path, ...]
    controllers: tuple[ControllerEntry, ...]
    pairs: tuple[tuple[str, str], ...]
    source: str = "<string>"
    text: str = ""
    training: TrainingSplit | None = None
    split: str = "test"

    @property
    def labels(self) -> list[str]:
        return [c.label for c in self.controllers]

    def scenarios(self, split: str | None = None) -> list[ScenarioSource]:
        """Every scenario of the spec: the grids' cartesian products, then the cases, then the files.

        A family spec's grids take the generator seeds of ``split`` (``"train"``, ``"dev"`` or
        ``"test"``; None: :attr:`split`); a plain sweep has one set of scenarios, whatever ``split`` says.
        """
        split = self.split if split is None else split
        check_choice("SweepSpec.scenarios", "split", split, SPLITS)
        out: list[ScenarioSource] = []
        for grid in self.grids:
            if self.training is not None:
                grid = (*grid, ("seed", self.training.seeds(split)))
            keys = [k for k, _ in grid]
            for values in itertools.product(*(v for _, v in grid)):
                params = dict(zip(keys, values))
                frozen = tuple(sorted(params.items()))
                try:
                    out.append(ScenarioSource("grid", frozen, generate_scenario(**params)))
                except ValueError as exc:
                    out.append(ScenarioSource("grid", frozen, None, str(exc)))
        out += [ScenarioSource("case", (("case", c),), make_scenario(c)) for c in self.cases]
        out += [ScenarioSource("file", (("file", str(f)),), load_scenario(f)) for f in self.files]
        return out

    def runs(self, code_version: str) -> list[RunTask]:
        """Every run of the spec (scenarios × controllers × seeds), in that order, but those of a
        controller on a scenario it cannot run (:meth:`unsupported`)."""
        tasks = []
        for src in self.scenarios():
            skey = src.key
            for c in self.controllers:
                if src.scenario is not None and unsupported(c.name, src.scenario):
                    continue
                for seed in self.seeds:
                    key = digest({"scenario": skey, "label": c.label, "controller": c.name,
                                  "options": c.options_dict, "seed": seed, "env": dict(self.env),
                                  "max_cycles": self.max_cycles, "code": code_version})
                    tasks.append(RunTask(key, src, c, seed, self.time_limit, self.max_cycles, self.env,
                                         code_version))
        return tasks

    def unsupported(self) -> dict[tuple[str, str], int]:
        """``{(controller label, reason): scenarios}`` of the combinations :meth:`runs` leaves out."""
        out: dict[tuple[str, str], int] = {}
        for src in self.scenarios():
            for c in self.controllers:
                why = None if src.scenario is None else unsupported(c.name, src.scenario)
                if why:
                    out[(c.label, why)] = out.get((c.label, why), 0) + 1
        return out


# ------------------------------------------------------------------------------------------ parsing
class _Reader:
    """Typed access to a spec's values; every error names the source and the key."""

    def __init__(self, src: str) -> None:
        self.src = src

    def fail(self, where: str, message: str) -> ValueError:
        return ValueError(f"{self.src}: {where}: {message}")

    def keys(self, table: Mapping[str, Any], known: Sequence[str], where: str) -> None:
        unknown = [k for k in table if k not in known]
        if unknown:
            names = ", ".join(repr(k) for k in unknown)
            raise ValueError(f"{self.src}: unknown key{'s' if len(unknown) > 1 else ''} {names} in {where}; "
                             f"known: {', '.join(known)}")

    def table(self, value: Any, where: str) -> Mapping[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(where, f"must be a table, got {value!r}")
        return value

    def string(self, value: Any, where: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(where, f"must be a non-empty string, got {value!r}")
        return value

    def strings(self, value: Any, where: str) -> tuple[str, ...]:
        if not isinstance(value, list):
            raise self.fail(where, f"must be a list of strings, got {value!r}")
        return tuple(self.string(v, f"{where}[{i}]") for i, v in enumerate(value))

    def integer(self, value: Any, where: str, minimum: int) -> int:
        try:
            return check_int(None, where, value, minimum)
        except ValueError as exc:
            raise ValueError(f"{self.src}: {exc}") from None

    def number(self, value: Any, where: str) -> float:
        """A positive finite number."""
        try:
            return check_real(None, where, value, positive=True)
        except ValueError as exc:
            raise ValueError(f"{self.src}: {exc}") from None


def _grid(r: _Reader, table: Any, where: str) -> tuple[tuple[str, tuple], ...]:
    table = r.table(table, where)
    r.keys(table, GRID_KEYS, where)
    if "n" not in table:
        raise r.fail(f"{where}.n", "is required (the team sizes)")
    grid = []
    for key in GRID_KEYS:  # a fixed key order: the same spec always expands in the same order
        if key not in table:
            continue
        values = table[key] if isinstance(table[key], list) else [table[key]]
        if not values:
            raise r.fail(f"{where}.{key}", "must not be an empty list")
        for i, v in enumerate(values):
            if isinstance(v, (dict, list)):
                raise r.fail(f"{where}.{key}[{i}]", f"must be a single value, got {v!r}")
        grid.append((key, tuple(values)))
    keys = [k for k, _ in grid]
    for values in itertools.product(*(v for _, v in grid)):  # every combination, cheaply (nothing generated)
        try:
            check_generator_args(**dict(zip(keys, values)))
        except (ValueError, TypeError) as exc:
            raise r.fail(where, f"{dict(zip(keys, values))}: {exc}") from None
    return tuple(grid)


def _controller(r: _Reader, table: Any, where: str) -> ControllerEntry:
    table = r.table(table, where)
    r.keys(table, _CONTROLLER_KEYS, where)
    if "name" not in table:
        raise r.fail(f"{where}.name", "is required (a controller name as `compare` takes it)")
    name = r.string(table["name"], f"{where}.name")
    label = r.string(table.get("label", name), f"{where}.label")
    options = r.table(table.get("options", {}), f"{where}.options")
    try:
        check_controller(name, options)
    except ValueError as exc:
        raise r.fail(f"{where}.options" if options and "unknown controller" not in str(exc) else f"{where}.name",
                     str(exc)) from None
    return ControllerEntry(label, name, _freeze(options))


def spec_from_toml(text: str, source: str = "<string>", base: Path | None = None) -> SweepSpec:
    """Parse and validate a sweep spec from TOML text; ``base`` resolves relative scenario files."""
    r = _Reader(source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{source}: malformed TOML: {exc}") from None
    r.keys(data, _TOP_KEYS, "the top level")
    if "name" not in data:
        raise r.fail("name", "is required")
    name = r.string(data["name"], "name")
    if "/" in name or name in (".", ".."):
        raise r.fail("name", f"must not contain '/' (it names the output folder), got {name!r}")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds:
        raise r.fail("seeds", f"must be a non-empty list of integers, got {seeds!r}")
    seeds = tuple(r.integer(s, f"seeds[{i}]", 0) for i, s in enumerate(seeds))
    if len(set(seeds)) != len(seeds):
        raise r.fail("seeds", f"lists a seed twice: {list(seeds)}")
    time_limit = r.number(data.get("time_limit", DEFAULT_TIME_LIMIT), "time_limit")
    max_cycles = None if "max_cycles" not in data else r.integer(data["max_cycles"], "max_cycles", 1)
    env = r.table(data.get("env", {}), "[env]")
    r.keys(env, _ENV_KEYS, "[env]")
    try:
        EnvConfig(**env)
    except (ValueError, TypeError) as exc:
        raise r.fail("[env]", str(exc)) from None
    grids_raw = data.get("grid", [])
    if not isinstance(grids_raw, list):
        raise r.fail("grid", "must be an array of tables ([[grid]])")
    grids = tuple(_grid(r, g, f"grid[{i}]") for i, g in enumerate(grids_raw))
    cases = r.strings(data.get("cases", []), "cases")
    for i, c in enumerate(cases):
        if c not in scenario_names():
            raise r.fail(f"cases[{i}]", f"unknown case {c!r}; registered: {', '.join(scenario_names())}")
    base = base or Path(".")
    files = tuple((base / f) for f in r.strings(data.get("files", []), "files"))
    for i, f in enumerate(files):
        try:
            load_scenario(f)
        except (OSError, ValueError) as exc:
            raise r.fail(f"files[{i}]", str(exc)) from None
    if not grids and not cases and not files:
        raise r.fail("the top level", "names no scenario: give [[grid]] tables, cases or files")
    raw = data.get("controllers")
    if not isinstance(raw, list) or not raw:
        raise r.fail("controllers", "must be a non-empty array of tables ([[controllers]])")
    controllers = tuple(_controller(r, c, f"controllers[{i}]") for i, c in enumerate(raw))
    labels = [c.label for c in controllers]
    for i, lab in enumerate(labels):
        if labels.index(lab) != i:
            raise r.fail(f"controllers[{i}].label", f"{lab!r} is used twice; give each controller its own label")
    report = r.table(data.get("report", {}), "[report]")
    r.keys(report, _REPORT_KEYS, "[report]")
    if "pairs" in report:
        pairs_raw = report["pairs"]
        if not isinstance(pairs_raw, list):
            raise r.fail("report.pairs", "must be a list of [label, label] pairs")
        pairs = []
        for i, p in enumerate(pairs_raw):
            if not isinstance(p, list) or len(p) != 2 or p[0] == p[1]:
                raise r.fail(f"report.pairs[{i}]", f"must be two different labels, got {p!r}")
            for lab in p:
                if lab not in labels:
                    raise r.fail(f"report.pairs[{i}]", f"unknown label {lab!r}; labels: {', '.join(labels)}")
            pairs.append((p[0], p[1]))
    else:
        pairs = list(itertools.combinations(labels, 2))
    training = None
    if "training" in data:
        training = _training(r, data["training"], env)
        # the observation slots the learned policies were trained with, for every controller of the test sweep
        env = {**env, "max_neighbours": training.max_neighbours, "obstacle_slots": training.obstacle_slots}
        if cases or files:
            raise r.fail("the top level", "a family spec ([training]) takes its scenarios from [[grid]] tables only "
                         "(the splits are generator seeds); move cases and files to a plain sweep")
        for i, grid in enumerate(grids):
            if any(k == "seed" for k, _ in grid):
                raise r.fail(f"grid[{i}].seed", "a family spec's grids give no seed: [training] train_seeds and "
                             "test_seeds do")
    split = data.get("split", "test")
    if split not in ("test", "dev"):
        raise r.fail("split", f"must be 'test' or 'dev', got {split!r}")
    if split == "dev":
        if training is None:
            raise r.fail("split", "is for a family spec ([training]): a plain sweep has one set of scenarios")
        if not training.dev_seeds:
            raise r.fail("split", "'dev' needs [training] dev_seeds (the development split's generator seeds)")
    return SweepSpec(name=name, description=str(data.get("description", "")), seeds=seeds, time_limit=time_limit,
                     max_cycles=max_cycles, env=tuple(sorted(env.items())), grids=grids, cases=cases, files=files,
                     controllers=controllers, pairs=tuple(pairs), source=source, text=text, training=training,
                     split=split)


def _training(r: _Reader, table: Any, env: Mapping[str, Any]) -> TrainingSplit:
    """The ``[training]`` table, validated (the learners' settings by their own configurations)."""
    table = r.table(table, "[training]")
    r.keys(table, TRAINING_KEYS, "[training]")
    splits = {}
    for key in ("train_seeds", "test_seeds"):
        if key not in table:
            raise r.fail(f"training.{key}", "is required (the generator seeds of the split)")
        raw = table[key]
        if not isinstance(raw, list) or not raw:
            raise r.fail(f"training.{key}", f"must be a non-empty list of integers, got {raw!r}")
        splits[key] = tuple(r.integer(v, f"training.{key}[{i}]", 0) for i, v in enumerate(raw))
    if "dev_seeds" in table:
        raw = table["dev_seeds"]
        if not isinstance(raw, list) or not raw:
            raise r.fail("training.dev_seeds", f"must be a non-empty list of integers, got {raw!r}")
        splits["dev_seeds"] = tuple(r.integer(v, f"training.dev_seeds[{i}]", 0) for i, v in enumerate(raw))
    names = {"train_seeds": "training", "test_seeds": "test", "dev_seeds": "development"}
    for a, b in (("train_seeds", "test_seeds"), ("train_seeds", "dev_seeds"), ("dev_seeds", "test_seeds")):
        common = sorted(set(splits.get(a, ())) & set(splits.get(b, ())))
        if common:
            raise r.fail("training", f"the {names[a]} and {names[b]} splits share the generator seed(s) {common}")
    for key in ("max_neighbours", "obstacle_slots"):
        if key in env:
            raise r.fail(f"env.{key}", f"is set by [training] {key} in a family spec")
    k = r.integer(table.get("max_neighbours", 4), "training.max_neighbours", 1)
    m = r.integer(table.get("obstacle_slots", 2), "training.obstacle_slots", 0)
    seed = r.integer(table.get("seed", 0), "training.seed", 0)
    learners = {}
    for name in ("dlpc", "ppo"):
        settings = dict(r.table(table.get(name, {}), f"[training.{name}]"))
        try:
            _check_learner(name, settings, k, m, seed)
        except (TypeError, ValueError) as exc:
            raise r.fail(f"[training.{name}]", str(exc)) from None
        learners[name] = _freeze(settings)
    return TrainingSplit(splits["train_seeds"], splits["test_seeds"], k, m, seed, learners["dlpc"], learners["ppo"],
                         splits.get("dev_seeds", ()))


def _check_learner(name: str, settings: dict[str, Any], k: int, m: int, seed: int) -> None:
    """Build the learner's configuration from ``settings`` (raises on unknown keys or bad values)."""
    own = ("max_neighbours", "obstacle_slots", "seed", "workers", "address", "env")
    given = sorted(set(settings) & set(own))
    if given:
        raise ValueError(f"{', '.join(given)} belong to [training] or the command line, not to [training.{name}]")
    if name == "dlpc":
        from baselines.dlpc.family import FamilyConfig

        fields_ = {f.name for f in dataclasses.fields(FamilyConfig) if f.init} - set(own)
        unknown = sorted(set(settings) - fields_)
        if unknown:
            raise ValueError(f"unknown key(s) {unknown}; known: {sorted(fields_)}")
        FamilyConfig(max_neighbours=k, obstacle_slots=m, seed=seed, **settings)
    elif settings:
        from baselines.ppo import PPOFamilyConfig

        PPOFamilyConfig.from_settings(settings)  # unknown keys and bad values, named


def load_spec(path: str | Path) -> SweepSpec:
    """Read a sweep spec file; scenario files in it are relative to the spec's folder.

    Raises ``ValueError`` (naming the file and the key) for an invalid spec, ``OSError`` when the
    file cannot be read.
    """
    path = Path(path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not valid UTF-8: {exc}") from None
    return spec_from_toml(text, str(path), base=path.parent)
