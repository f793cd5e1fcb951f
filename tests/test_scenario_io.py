"""TOML scenario files: round trips, strict schema checks, error messages, atomic saves."""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest

import formation_env.scenario_io as scenario_io
from formation_env.leader import LeaderProfile, leader_trajectory
from formation_env.registry import make_scenario, resolve_scenario, scenario_names
from formation_env.scenario import Obstacle, Scenario
from formation_env.scenario_io import load_scenario, save_scenario, scenario_from_toml, scenario_to_toml

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "scenarios" / "example.toml"
CASES = ("case1.1", "case1.2", "case2.1", "case2.2", "case3")

MINIMAL = """\
name = "mini"

[graph]
adjacency = [[0, 1], [1, 0]]
leader_gains = [1, 0]

[[robots]]
start = [0.0, 0.0, 0.0]
offset = [-1.0, 0.0]

[[robots]]
start = [0.0, 1.0, 0.0]
offset = [-1.0, 1.0]
"""


def _write(tmp_path: Path, text: str, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# ------------------------------------------------------------------------------ round trips
def test_registry_lists_the_expected_cases() -> None:
    assert set(CASES) <= set(scenario_names())


@pytest.mark.parametrize("case", CASES)
def test_round_trip_registered_case(case: str, tmp_path: Path) -> None:
    scenario = make_scenario(case)
    path = tmp_path / f"{case}.toml"
    save_scenario(scenario, path)
    loaded = load_scenario(path)
    assert loaded == scenario
    assert scenario_from_toml(scenario_to_toml(scenario)) == scenario
    # The text itself is stable: writing the loaded scenario again gives the same document.
    assert scenario_to_toml(loaded) == path.read_text(encoding="utf-8")


def test_round_trip_keeps_non_default_fields() -> None:
    base = make_scenario("case3")
    assert base.initial_broadcast_velocities != ((0.0, 0.0), (0.0, 0.0))
    assert base.plant == "kinematic" and base.bounds.speed == 3.0
    text = scenario_to_toml(base)
    assert "broadcast_velocity" in text
    case11 = make_scenario("case1.1")
    assert case11.metric_adjacency != case11.adjacency
    assert "metric_adjacency" in scenario_to_toml(case11)
    assert "metric_adjacency" not in scenario_to_toml(make_scenario("case1.2"))


def test_round_trip_awkward_floats_and_name() -> None:
    base = make_scenario("case2.2")
    rng = np.random.default_rng(3)
    poses = np.asarray(base.poses0) + rng.normal(scale=1e-3, size=(3, 3))
    poses[0, 2] = 0.1 + 0.2  # 0.30000000000000004
    poses[1, 2] = 1e-300
    poses[2, 2] = -0.0
    weird = base.with_(
        name='odd "name" \\ with\ttab, newline\n, ünïcode and \x7f',
        initial_poses=poses,
        leader=LeaderProfile(start=(1.5, 1.2, 1 / 3), speed=2.0 / 7.0, amplitude=0.1, frequency=0.05),
        robot_radius=1.0 / 30.0,
        dt=1.0 / 30.0,
        duration=1e3 / 3,
    )
    loaded = scenario_from_toml(scenario_to_toml(weird))
    assert loaded == weird
    assert loaded.name == weird.name
    assert loaded.poses0[0, 2] == 0.1 + 0.2


def test_written_document_is_valid_toml_with_floats() -> None:
    import tomllib

    data = tomllib.loads(scenario_to_toml(make_scenario("case1.2")))
    assert isinstance(data["graph"]["adjacency"][0][1], float)
    assert len(data["robots"]) == 3
    assert data["obstacles"][0]["radius"] == 0.25


def test_scenario_to_toml_rejects_non_scenarios() -> None:
    with pytest.raises(ValueError, match="Scenario"):
        scenario_to_toml({"name": "x"})  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ atomic save
def test_save_is_atomic_and_leaves_no_temp_files(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    save_scenario(make_scenario("case1.1"), path)
    save_scenario(make_scenario("case3"), path)  # overwrite
    assert load_scenario(path) == make_scenario("case3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_save_failure_keeps_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "s.toml"
    save_scenario(make_scenario("case1.1"), path)
    before = path.read_bytes()

    def boom(src: str, dst: str) -> None:
        raise OSError("disk on fire")

    monkeypatch.setattr(scenario_io.os, "replace", boom)
    with pytest.raises(OSError, match="disk on fire"):
        save_scenario(make_scenario("case3"), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_save_fsyncs_before_replace(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(scenario_io.os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(scenario_io.os, "replace", lambda a, b: (calls.append("replace"), real_replace(a, b))[1])
    save_scenario(make_scenario("case1.2"), tmp_path / "s.toml")
    assert "replace" in calls and calls.index("fsync") < calls.index("replace")


def test_save_permissions(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    save_scenario(make_scenario("case1.1"), path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    path.chmod(0o600)
    save_scenario(make_scenario("case1.2"), path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


# ------------------------------------------------------------------------------ strict schema
def test_minimal_file_uses_defaults(tmp_path: Path) -> None:
    s = load_scenario(_write(tmp_path, MINIMAL))
    assert s.n == 2 and s.name == "mini"
    assert s.dt == 0.1 and s.duration == 40.0 and s.plant == "dynamic"
    assert s.leader == LeaderProfile() and s.obstacles == ()
    assert s.initial_broadcast_velocities == ((0.0, 0.0), (0.0, 0.0))


UNKNOWN_KEY_CASES = {
    "top": (MINIMAL.replace('name = "mini"', 'name = "mini"\nspeeed = 3'), "speeed", "the top level"),
    "leader": (MINIMAL + "\n[leader]\nspead = 0.3\n", "spead", "[leader]"),
    "graph": (MINIMAL.replace("leader_gains = [1, 0]", "leader_gains = [1, 0]\nadjacancy = 1"),
              "adjacancy", "[graph]"),
    "bounds": (MINIMAL + "\n[bounds]\ntorqe = 0.3\n", "torqe", "[bounds]"),
    "robot": (MINIMAL + "\n[robot]\nmass = 4.0\n", "mass", "[robot]"),
    "robots": (MINIMAL.replace("offset = [-1.0, 1.0]", "offset = [-1.0, 1.0]\nheading = 0.0"),
               "heading", "[[robots]] entry 1 (robot_1)"),
    "obstacles": (MINIMAL + "\n[[obstacles]]\ncenter = [5.0, 5.0]\nradius = 0.2\ncolour = 'red'\n",
                  "colour", "[[obstacles]] entry 0"),
}


@pytest.mark.parametrize("where", sorted(UNKNOWN_KEY_CASES))
def test_unknown_key_is_named_with_table_and_file(where: str, tmp_path: Path) -> None:
    text, key, table = UNKNOWN_KEY_CASES[where]
    path = _write(tmp_path, text)
    with pytest.raises(ValueError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert msg.startswith(str(path))
    assert f"unknown key '{key}'" in msg
    assert f"in {table};" in msg
    assert "known:" in msg


def test_unknown_key_lists_the_known_keys(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"known: start, speed, omega, amplitude, frequency, lookahead"):
        load_scenario(_write(tmp_path, MINIMAL + "\n[leader]\nspead = 0.3\n"))


def test_several_unknown_keys_are_all_named(tmp_path: Path) -> None:
    text = MINIMAL.replace('name = "mini"', 'name = "mini"\nfoo = 1\nbar = 2')
    with pytest.raises(ValueError, match=r"unknown keys 'foo', 'bar' in the top level"):
        load_scenario(_write(tmp_path, text))


def test_malformed_toml(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL + "\n[leader\nspeed = 0.3\n", name="broken.toml")
    with pytest.raises(ValueError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: malformed TOML")
    assert re.search(r"line \d+", msg)  # tomllib's own message is kept


def test_invalid_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(MINIMAL.replace("mini", "m\xe9").encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1\.toml: not valid UTF-8"):
        load_scenario(path)


def test_missing_file_is_an_os_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_scenario(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    "edit, missing",
    [
        (lambda t: t.replace('name = "mini"\n', ""), "name"),
        (lambda t: t[: t.index("[[robots]]")], "robots"),
        (lambda t: t.replace("adjacency = [[0, 1], [1, 0]]\n", ""), "graph.adjacency (or graph.edges)"),
        (lambda t: t.replace("leader_gains = [1, 0]\n", ""), "graph.leader_gains"),
        (lambda t: t.replace("start = [0.0, 1.0, 0.0]\n", ""), "robots[1].start"),
        (lambda t: t.replace("offset = [-1.0, 0.0]\n", ""), "robots[0].offset"),
        (lambda t: t + "\n[[obstacles]]\ncenter = [5.0, 5.0]\n", "obstacles[0].radius"),
    ],
)
def test_missing_required_key(edit, missing: str, tmp_path: Path) -> None:
    path = _write(tmp_path, edit(MINIMAL))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: missing required key: {re.escape(missing)}$"):
        load_scenario(path)


def test_missing_graph_table_names_both_keys_and_name(tmp_path: Path) -> None:
    text = MINIMAL.replace('name = "mini"\n', "")
    text = text.replace("[graph]\nadjacency = [[0, 1], [1, 0]]\nleader_gains = [1, 0]\n", "")
    with pytest.raises(ValueError, match=r"missing required keys: name, graph\.adjacency, graph\.leader_gains"):
        load_scenario(_write(tmp_path, text))


@pytest.mark.parametrize(
    "old, new, field",
    [
        ('name = "mini"', 'name = "mini"\ndt = "fast"', "dt"),
        ('name = "mini"', "name = 7", "name"),
        ('name = "mini"', 'name = "mini"\nplant = 1', "plant"),
        ('name = "mini"', 'name = "mini"\nrobot_radius = true', "robot_radius"),
        ("leader_gains = [1, 0]", "leader_gains = [1, 'x']", r"graph.leader_gains[1]"),
        ("adjacency = [[0, 1], [1, 0]]", "adjacency = [[0, 1], 1]", r"graph.adjacency[1]"),
        ("adjacency = [[0, 1], [1, 0]]", "adjacency = [[0, 1], [1, '0']]", r"graph.adjacency[1][1]"),
        ("start = [0.0, 0.0, 0.0]", "start = [0.0, 0.0]", r"robots[0].start"),
        ("start = [0.0, 0.0, 0.0]", "start = [0.0, 'a', 0.0]", r"robots[0].start[1]"),
        ("offset = [-1.0, 1.0]", "offset = 'left'", r"robots[1].offset"),
    ],
)
def test_type_errors_name_the_field(old: str, new: str, field: str, tmp_path: Path) -> None:
    assert old in MINIMAL
    path = _write(tmp_path, MINIMAL.replace(old, new, 1))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {re.escape(field)} must be"):
        load_scenario(path)


@pytest.mark.parametrize(
    "extra, field",
    [
        ("\n[leader]\nspeed = 'fast'\n", "leader.speed"),
        ("\n[leader]\nstart = [0, 0]\n", "leader.start"),
        ("\n[bounds]\ntorque = [1]\n", "bounds.torque"),
        ("\n[robot]\nm_p = '4'\n", "robot.m_p"),
        ("\n[[obstacles]]\ncenter = [1, 2, 3]\nradius = 0.1\n", "obstacles[0].center"),
        ("\n[[obstacles]]\ncenter = [9, 9]\nradius = 'big'\n", "obstacles[0].radius"),
    ],
)
def test_type_errors_in_tables_name_the_field(extra: str, field: str, tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL + extra)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {re.escape(field)}(\[\d+\])? must be"):
        load_scenario(path)


@pytest.mark.parametrize(
    "text, field",
    [
        (MINIMAL.replace('name = "mini"', 'name = "mini"\nleader = 3'), "leader must be a table"),
        (MINIMAL.replace('name = "mini"', 'name = "mini"\nobstacles = [1, 2]'),
         "obstacles must be an array of tables"),
        ('name = "x"\nrobots = []\n[graph]\nadjacency = []\nleader_gains = []\n', "robots must list at least one"),
    ],
)
def test_structure_errors(text: str, field: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=re.escape(field)):
        load_scenario(_write(tmp_path, text))


def test_robot_starting_inside_obstacle_names_the_robot(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL + "\n[[obstacles]]\ncenter = [0.1, 1.0]\nradius = 0.2\n")
    with pytest.raises(ValueError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    assert "robot_1" in msg and "obstacle 0" in msg


@pytest.mark.parametrize(
    "old, new, fragment",
    [
        ('name = "mini"', 'name = "mini"\nplant = "hover"', "plant"),
        ('name = "mini"', 'name = "mini"\ndt = -0.1', "dt"),
        ("leader_gains = [1, 0]", "leader_gains = [0, 0]", "leader cannot reach"),
        ("adjacency = [[0, 1], [1, 0]]", "adjacency = [[0, 1, 0], [1, 0, 0]]", "adjacency"),
    ],
)
def test_scenario_validation_errors_get_the_file_prefix(old: str, new: str, fragment: str, tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL.replace(old, new, 1))
    with pytest.raises(ValueError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: ")
    assert fragment in str(info.value)


def test_sub_object_validation_errors_get_the_file_prefix(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL + "\n[robot]\nm_p = -1.0\n")
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: robot\.m_p"):  # the file's key
        load_scenario(path)
    path = _write(tmp_path, MINIMAL + "\n[[obstacles]]\ncenter = [9.0, 9.0]\nradius = -1.0\n")
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: obstacles\[0\]\.radius"):
        load_scenario(path)


def test_values_reach_the_scenario(tmp_path: Path) -> None:
    text = MINIMAL.replace('name = "mini"', 'name = "mini"\ndt = 0.05\nduration = 3\nplant = "kinematic"\n'
                                            'robot_radius = 0.1\noffsets_frame = "leader"')
    text += ("\n[leader]\nstart = [1, 2, 0.5]\nspeed = 0.5\nomega = 0.01\n"
             "\n[bounds]\nspeed = 1.5\n\n[robot]\nm_p = 3.0\nD = 0.2\n"
             "\n[[obstacles]]\ncenter = [4, 4]\nradius = 0.5\n")
    text = text.replace("offset = [-1.0, 0.0]", "offset = [-1.0, 0.0]\nbroadcast_velocity = [0.5, 0.0]")
    s = load_scenario(_write(tmp_path, text))
    assert (s.dt, s.duration, s.plant, s.robot_radius, s.offsets_frame) == (0.05, 3.0, "kinematic", 0.1, "leader")
    assert s.leader == LeaderProfile(start=(1.0, 2.0, 0.5), speed=0.5, omega=0.01)
    assert s.bounds.speed == 1.5 and s.bounds.torque == 0.25
    assert s.robot.m_p == 3.0 and s.robot.D == 0.2 and s.robot.b == 0.125
    assert s.obstacles == (Obstacle(4.0, 4.0, 0.5),)
    assert s.initial_broadcast_velocities == ((0.5, 0.0), (0.0, 0.0))
    assert s.offsets == ((-1.0, 0.0), (-1.0, 1.0))


def test_docstring_schema_example_loads() -> None:
    doc = scenario_io.__doc__
    assert doc is not None
    block = re.search(r"```toml\n(.*?)```", doc, re.S)
    assert block is not None
    s = scenario_from_toml(block.group(1), "docstring")
    assert s.name == "my-scenario" and s.n == 3 and len(s.obstacles) == 1


# ------------------------------------------------------------------------------ example file
def test_example_file_loads() -> None:
    s = load_scenario(EXAMPLE)
    assert s.n == 4 and len(s.obstacles) == 1
    assert s.leader.curved
    a = s.A
    assert np.array_equal(a, a.T) and np.all(a.sum(axis=1) == 2)  # a ring of four
    # The obstacle sits on the leader's path.
    path, _ = leader_trajectory(s.leader, s.dt, s.steps)
    obs = s.obstacles[0]
    assert np.min(np.hypot(path[:, 0] - obs.x, path[:, 1] - obs.y)) < obs.radius
    # And on the desired track of at least one robot, so the example exercises avoidance.
    tracks = path[:, None, :2] + s.offsets_array[None]
    assert np.min(np.hypot(tracks[..., 0] - obs.x, tracks[..., 1] - obs.y)) < s.safe_radii[0]


def test_resolve_scenario_accepts_the_example(monkeypatch: pytest.MonkeyPatch) -> None:
    expected = load_scenario(EXAMPLE)
    assert resolve_scenario(str(EXAMPLE)) == expected
    assert resolve_scenario(EXAMPLE) == expected
    monkeypatch.chdir(REPO)
    assert resolve_scenario("scenarios/example.toml") == expected


def test_resolve_scenario_reports_bad_file(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL.replace('name = "mini"', 'name = "mini"\noops = 1'))
    with pytest.raises(ValueError, match="unknown key 'oops'"):
        resolve_scenario(str(path))


def test_scenarios_are_plain_values() -> None:
    s = load_scenario(EXAMPLE)
    assert isinstance(s, Scenario)
    assert hash(s) == hash(load_scenario(EXAMPLE))


def test_sparse_graphs_are_written_as_edges_and_read_back_equal():
    from formation_env.generator import generate_scenario

    ring = generate_scenario(300, graph="ring", seed=2, duration=1.0)
    text = scenario_to_toml(ring)
    assert "edges = [" in text and "adjacency" not in text
    assert len(text) < 300 * 300  # the dense matrix alone would take 300² numbers
    assert scenario_from_toml(text) == ring
    dense = generate_scenario(5, graph="complete", seed=2, duration=1.0)
    assert "adjacency = [" in scenario_to_toml(dense) and scenario_from_toml(scenario_to_toml(dense)) == dense
    both = text.replace("leader_gains =", "adjacency = [[0.0]]\nleader_gains =", 1)
    with pytest.raises(ValueError, match="graph.adjacency or graph.edges, not both"):
        scenario_from_toml(both)
