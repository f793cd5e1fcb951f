"""The observation layout: named fields tile each block, and the env writes each field where the layout says."""

import numpy as np
import pytest

from formation_env import FormationEnv
from formation_env.generator import generate_scenario
from formation_env.layout import BLOCKS, LEADER, NEARBY, NEIGHBOUR, OBSTACLE, OWN, Block, Field, ObsLayout


@pytest.mark.parametrize("block", list(BLOCKS.values()), ids=list(BLOCKS))
def test_fields_tile_their_block(block):
    covered = []
    for f in block.fields:
        sl = block[f.name]
        assert sl.stop - sl.start == f.width
        covered += list(range(sl.start, sl.stop))
    assert covered == list(range(block.width))
    low, high = block.bounds()
    assert len(low) == len(high) == block.width and all(a <= b for a, b in zip(low, high))


def test_field_lookups_name_what_is_wrong():
    with pytest.raises(KeyError, match="block own has no field 'speed'; its fields: position, heading"):
        OWN["speed"]
    with pytest.raises(ValueError, match="field own.position has 2 columns"):
        OWN.index("position")
    with pytest.raises(ValueError, match="two fields named 'mask'"):
        Block("bad", Field("mask"), Field("mask"))
    with pytest.raises(ValueError, match="unknown observation block 'walls'"):
        ObsLayout(1).field("walls", "mask")
    with pytest.raises(IndexError, match="neighbour slot 2 out of range"):
        ObsLayout(2).field("neighbour", "mask", 2)
    with pytest.raises(AttributeError, match="immutable"):
        OWN.width = 3


def test_layout_fields_and_bounds():
    lay = ObsLayout(neighbours=2, obstacles=3, nearby=1)
    assert lay.field("own", "error") == OWN["error"]
    start = lay.neighbour_start + NEIGHBOUR.width
    assert lay.field("neighbour", "relative_offset", 1) == slice(start + 6, start + 8)
    assert lay.field("obstacle", "safe_radius", 2).start == lay.nearby_start - 1
    assert lay.field("nearby", "relative_velocity", 0) == slice(lay.size - 2, lay.size)
    low, high = lay.bounds()
    assert low.shape == high.shape == (lay.size,) and low.dtype == np.float32
    assert low[lay.field("leader", "mask")] == 0 and high[lay.field("leader", "heading")].tolist() == [1, 1]
    obs = np.arange(3 * lay.size, dtype=float).reshape(3, lay.size)
    slots = lay.slots(obs, "obstacle")
    assert slots.shape == (3, 3, OBSTACLE.width)
    assert slots[1, 2, 0] == obs[1, lay.obstacle(2).start]


def test_env_writes_each_field_where_the_layout_says():
    """Every field read through the layout holds its quantity, computed here from the env's state."""
    sc = generate_scenario(6, graph="random", obstacles=2, seed=5)
    env = FormationEnv(sc, obstacle_slots=3, nearby_slots=3)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs, *_ = env.step({a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents})
    lay = env.layout
    o = np.array([obs[a] for a in env.agents], dtype=np.float64)
    pos = o[:, lay.field("own", "position")]
    offsets = o[:, lay.field("own", "offset")]
    heading = o[:, lay.field("own", "heading")]
    np.testing.assert_allclose(np.hypot(heading[:, 0], heading[:, 1]), 1.0, rtol=1e-6)
    nbr, weight = sc.neighbours(lay.neighbours)
    for i in range(sc.n):
        for k in range(lay.neighbours):
            if weight[i, k] <= 0:
                assert not o[i, lay.neighbour(k)].any()
                continue
            j = nbr[i, k]
            assert o[i, lay.field("neighbour", "mask", k)] == 1
            np.testing.assert_allclose(o[i, lay.field("neighbour", "weight", k)], weight[i, k], rtol=1e-6)
            np.testing.assert_allclose(o[i, lay.field("neighbour", "relative_position", k)], pos[j] - pos[i],
                                       atol=1e-5)
            np.testing.assert_allclose(o[i, lay.field("neighbour", "relative_offset", k)],
                                       offsets[j] - offsets[i], atol=1e-5)
        pinned = sc.b[i] > 0
        assert o[i, lay.field("leader", "mask")] == float(pinned)
        np.testing.assert_allclose(o[i, lay.field("leader", "gain")], sc.b[i], rtol=1e-6)
        for k in range(2):  # two obstacles in three slots: the third is padding
            centre = pos[i] + o[i, lay.field("obstacle", "relative_position", k)]
            safe = o[i, lay.field("obstacle", "safe_radius", k)][0]
            assert any(np.allclose(centre, ob[:2], atol=1e-4) and np.isclose(safe, ob[2], atol=1e-5)
                       for ob in np.column_stack([sc.obstacle_array[:, :2], sc.safe_radii]))
        assert not o[i, lay.obstacle(2)].any()
        for k in range(lay.nearby):
            if o[i, lay.field("nearby", "mask", k)]:
                other = pos[i] + o[i, lay.field("nearby", "relative_position", k)]
                assert np.min(np.hypot(*(pos - other).T)) < 1e-4
    assert LEADER.width + OWN.width == lay.neighbour_start and NEARBY.width * lay.nearby == lay.size - lay.nearby_start
