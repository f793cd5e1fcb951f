"""Seeded fuzzing of every input surface: thousands of generated bad inputs, each of which must get the
documented error (``ValueError``, or argparse's exit status 2 on the command line) naming the agent,
field or option at fault, and must leave the object it was offered to unchanged."""

import contextlib
import io
import math
import re

import numpy as np
import pytest
import torch

import formation_env
from baselines.dlpc import DLPCConfig, DLPCController
from baselines.dlpc.checkpoint import load_checkpoint, save_checkpoint
from benchmarks.cli import main as bench_main
from formation_env import LeaderProfile, Obstacle
from formation_env.generator import generate_scenario
from formation_env.scenario_io import scenario_from_toml, scenario_to_toml

SEED = 20261217
HUGE = 10 ** 400  # a Python integer beyond float range


def _bad_scalar(rng: np.random.Generator):
    """A value that is not one real number (or not a finite one)."""
    return [lambda: "0.5", lambda: b"1", lambda: 1 + 1j, lambda: True, lambda: None, lambda: HUGE, lambda: -HUGE,
            lambda: math.nan, lambda: math.inf, lambda: -math.inf, lambda: np.datetime64("2020-01-01"),
            lambda: [0.1], lambda: {"x": 1}, lambda: np.complex128(0.5 + 0.1j)][rng.integers(14)]()


def _bad_vector(rng: np.random.Generator, length: int):
    """A value that is not ``length`` finite real numbers."""
    good = rng.normal(size=length).tolist()
    kind = rng.integers(9)
    if kind == 0:  # one bad entry
        good[rng.integers(length)] = _bad_scalar(rng)
        return good
    if kind == 1:
        return np.array([str(v) for v in good])  # numeric strings
    if kind == 2:
        return np.array(good) + 1j * (rng.random() + 0.1)
    if kind == 3:
        return np.arange(length).astype(str(rng.choice(["datetime64[s]", "timedelta64[s]"])))
    if kind == 4:
        return np.array([v > 0 for v in good])
    if kind == 5:
        return rng.normal(size=length + int(rng.integers(1, 3))).tolist()  # too long
    if kind == 6:
        return rng.normal(size=(length, 2)).tolist()  # wrong rank
    if kind == 7:
        return "".join(str(v) for v in good)
    return [good[:1], good[1:]]  # ragged


# ------------------------------------------------------------------------------------------ actions
def test_fuzzed_actions_are_refused_naming_the_agent_and_change_nothing():
    rng = np.random.default_rng(SEED)
    env = formation_env.parallel_env(scenario=generate_scenario(5, graph="ring", seed=1, duration=5.0))
    env.reset(seed=0)
    agents = list(env.agents)
    state = env.plant_state.copy()
    cases = 0
    for _ in range(800):
        actions = {a: rng.uniform(-0.1, 0.1, 2) for a in agents}
        kind = rng.integers(10)
        if kind == 0:  # an unknown agent
            name = rng.choice(["robot_99", "robot_-1", "Robot_0", "", "leader"])
            actions[str(name)] = np.zeros(2)
            expected = re.escape(str(name)) if name else "unknown agent"
        elif kind == 1:  # a missing agent
            victim = agents[rng.integers(len(agents))]
            del actions[victim]
            expected = victim
        else:
            victim = agents[rng.integers(len(agents))]
            actions[victim] = _bad_vector(rng, 2) if kind > 3 else _bad_scalar(rng)
            expected = victim
        with pytest.raises(ValueError, match=expected):
            env.step(actions)
        cases += 1
    np.testing.assert_array_equal(env.plant_state, state)
    assert env.step_count == 0 and cases == 800


# ----------------------------------------------------------------------------------------- scenarios
_SCALARS = ("dt", "duration", "robot_radius")
_TABLES = {"initial_poses": 3, "offsets": 2, "initial_broadcast_velocities": 2}


def test_fuzzed_scenario_fields_are_refused_naming_the_field():
    rng = np.random.default_rng(SEED + 1)
    sc = generate_scenario(4, graph="ring", obstacles=1, seed=3, duration=5.0)
    n = sc.n
    for _ in range(600):
        kind = rng.integers(8)
        if kind == 0:
            name = str(rng.choice(_SCALARS))
            extremes = [-1.0, 1e308] if name == "robot_radius" else [-1.0, 0.0, 5e-324, 1e308]
            value = _bad_scalar(rng) if rng.random() < 0.8 else rng.choice(extremes)
            changes, field = {name: value}, name
        elif kind in (1, 2):
            name = str(rng.choice(list(_TABLES)))
            rows = [list(r) for r in getattr(sc, name)]
            if rng.random() < 0.5:
                rows[rng.integers(n)] = _bad_vector(rng, _TABLES[name])
                value = rows
            else:
                value = rng.normal(size=(n + int(rng.integers(1, 3)), _TABLES[name]))  # wrong robot count
            changes, field = {name: value}, name
        elif kind == 3:
            a = sc.A
            pick = rng.integers(4)
            if pick == 0:
                a = a.astype(str)
            elif pick == 1:
                a = a + 1j
            elif pick == 2:
                a = a.tolist()
                a[rng.integers(n)][rng.integers(n)] = _bad_scalar(rng)
            else:
                a = np.zeros((n, n))  # nobody but robot_0 hears anything: the others cannot reach the leader
            changes, field = {"adjacency": a}, ("adjacency" if pick < 3 else "leader")
        elif kind == 4:
            gains = sc.b.tolist()
            gains[rng.integers(n)] = _bad_scalar(rng)
            changes, field = {"leader_gains": gains}, "leader_gains"
        elif kind == 5:
            value = rng.choice([5, None, "abc", 1.5, Obstacle(0.0, 0.0, 1.0)], p=[0.25, 0.25, 0.2, 0.15, 0.15])
            changes, field = {"obstacles": value}, "obstacles"
        elif kind == 6:  # an obstacle on a robot's start
            x, y = sc.positions0[rng.integers(n)]
            changes, field = {"obstacles": (Obstacle(float(x), float(y), 0.2),)}, "inside the safe radius"
        else:
            name = str(rng.choice(["plant", "offsets_frame", "name", "leader", "bounds", "robot"]))
            changes, field = {name: rng.choice([5, "", None] if name == "name" else [5, "", "legged", None])}, name
        with pytest.raises(ValueError, match=re.escape(field)):
            sc.with_(**changes)


def test_fuzzed_leader_profiles_are_refused_naming_the_field():
    rng = np.random.default_rng(SEED + 2)
    names = ("speed", "omega", "amplitude", "frequency", "lookahead")
    for _ in range(150):
        if rng.random() < 0.4:
            kwargs, field = {"start": _bad_vector(rng, 3)}, "leader.start"
        else:
            name = str(rng.choice(names))
            kwargs, field = {name: _bad_scalar(rng)}, f"leader.{name}"
        with pytest.raises(ValueError, match=re.escape(field)):
            LeaderProfile(**kwargs)


# ------------------------------------------------------------------------------------- TOML files
_BAD_TOKENS = ('"abc"', "true", str(HUGE), "nan", "inf", "[]", "{ x = 1 }", "-inf")
_BAD_VECTORS = ("[1.0]", '[1.0, "x", 2.0]', "[1.0, 2.0, 3.0, 4.0]")


def _key_lines(text: str) -> list[tuple[int, int, str, str]]:
    """(first line, last line, key, the field name a message must carry) of every ``key = value``; the
    value of a multi-line array runs to its closing ``]`` at the start of a line."""
    lines = text.splitlines()
    out, section, counts = [], "", {}
    for k, line in enumerate(lines):
        head = line.split("#")[0].strip()
        if re.match(r"\[\[?[A-Za-z]", head) is None and not re.match(r"^[A-Za-z_]+ *=", head):
            continue  # an element or the closing bracket of a multi-line array
        if head.startswith("[["):
            table = head.strip("[]")
            counts[table] = counts.get(table, -1) + 1
            section = f"{table}[{counts[table]}]"
        elif head.startswith("["):
            section = head.strip("[]")
        else:
            key = head.split("=")[0].strip()
            stop = next(m for m in range(k + 1, len(lines)) if lines[m] == "]") if head.endswith("[") else k
            out.append((k, stop, key, key if not section else f"{section}.{key}"))
    return out


def test_fuzzed_scenario_files_are_refused_naming_the_key():
    rng = np.random.default_rng(SEED + 3)
    # five robots: none of the bad vectors has a valid length anywhere (start 3, offset 2, gains 5)
    text = scenario_to_toml(generate_scenario(5, graph="ring", obstacles=1, seed=3, duration=5.0))
    scenario_from_toml(text)  # the unmutated file is valid
    lines = text.splitlines()
    keys = _key_lines(text)
    # vectors are fuzzed too, one line or several
    assert {"name", "dt", "speed", "start", "offset", "leader_gains", "center"} <= {key for *_, key, _ in keys}
    for _ in range(450):
        mutated = list(lines)
        k, stop, key, field = keys[rng.integers(len(keys))]
        kind = rng.integers(4)
        if kind <= 1 and key in ("name", "plant", "offsets_frame"):  # string keys: a non-string or bad choice
            choices = ["5", "true", "[1]", '"legged"' if key != "name" else '""']
            mutated[k:stop + 1] = [f"{key} = {rng.choice(choices)}"]
        elif kind <= 1:
            mutated[k:stop + 1] = [f"{key} = {rng.choice(_BAD_TOKENS)}"]
        elif kind == 2:  # an unknown key next to this one
            mutated.insert(k, "spead = 1.0")
            field = "spead"
        else:  # a vector of the wrong length, or a string inside it
            mutated[k:stop + 1] = [f"{key} = {rng.choice(_BAD_VECTORS)}"]
        with pytest.raises(ValueError, match=re.escape(field)):
            scenario_from_toml("\n".join(mutated))


# ------------------------------------------------------------------------------------- checkpoints
def test_fuzzed_checkpoints_are_refused(tmp_path):
    rng = np.random.default_rng(SEED + 4)
    sc = formation_env.make_scenario("case3")
    pol = DLPCController(sc, config=DLPCConfig(seed=5))
    path = save_checkpoint(tmp_path / "c.dlpc", pol.shared_weights(), config=pol.config, max_neighbours=pol.k_model,
                           scenario_family="case3", training_steps=7)
    raw = path.read_bytes()
    bad = tmp_path / "bad.dlpc"
    for _ in range(100):
        data = bytearray(raw)
        kind = rng.integers(3)
        if kind == 0:  # flipped bytes anywhere
            for i in rng.integers(0, len(data), int(rng.integers(1, 4))):
                data[i] ^= int(rng.integers(1, 256))
        elif kind == 1:  # truncated
            data = data[: int(rng.integers(0, len(data)))]
        else:  # garbage appended or inserted
            at = int(rng.integers(0, len(data)))
            data[at:at] = rng.bytes(int(rng.integers(1, 32)))
        bad.write_bytes(bytes(data))
        with pytest.raises(ValueError, match="DLPC checkpoint|not a DLPC checkpoint"):
            load_checkpoint(bad)
    assert torch.equal(load_checkpoint(path)["weights"]["Wa"], pol.shared_weights()["Wa"])


# ---------------------------------------------------------------------------------- command line
_OPTIONS = {
    "throughput": {"--seed": "int0", "--seconds": "pos", "--robots": "ints"},
    "compare": {"--seed": "int0", "--max-cycles": "int1"},
    "run": {"--seed": "int0", "--max-cycles": "int1"},
    "scale": {"--steps": "int1", "--threads": "int1", "--robots": "ints", "--seed": "int0"},
    "sweep": {"--workers": "int1", "--retries": "int0"},
}


def _bad_option_value(rng: np.random.Generator, kind: str) -> str:
    pool = {"int0": ["-1", "-3", "1.5", "x", "", "nan"], "int1": ["0", "-2", "2.5", "ten", ""],
            "pos": ["-1", "0", "nan", "inf", "-inf", "abc", ""], "ints": ["three", "0", "-1,2", "1,,x", ""]}[kind]
    return str(rng.choice(pool))


def test_fuzzed_command_line_options_exit_2_naming_the_option():
    rng = np.random.default_rng(SEED + 5)
    for _ in range(120):
        command = str(rng.choice(list(_OPTIONS)))
        option = str(rng.choice(list(_OPTIONS[command])))
        argv = [command, option, _bad_option_value(rng, _OPTIONS[command][option])]
        if command == "sweep":
            argv += ["--spec", "sweeps/smoke.toml"]
        err = io.StringIO()
        with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exc:
            bench_main(argv)
        assert exc.value.code == 2, argv
        assert option in err.getvalue() and "Traceback" not in err.getvalue(), (argv, err.getvalue())
