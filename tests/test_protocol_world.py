"""protocol/world.py: the scenario file shared by sitl_sim and gcs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from protocol.world import (
    Box,
    Cylinder,
    ScenarioError,
    Sphere,
    builtin_scenarios,
    load_scenario,
    parse_scenario,
    signed_distance,
)

MINIMAL = """
[workspace]
min = [-5.0, -5.0, 0.0]
max = [5.0, 5.0, 5.0]
[target]
start = [0.0, 0.0]
[[target.phases]]
duration_s = inf
speed_m_s = 1.0
turn_rate_rad_s = 0.1
"""


def test_builtin_paper_world_matches_the_paper() -> None:
    assert {"paper", "paper-light"} <= set(builtin_scenarios())
    scn = load_scenario("paper")
    assert len(scn.obstacles) == 8
    assert all(isinstance(o, Box) and o.size[:2] == (1.6, 1.6) for o in scn.obstacles)
    heights = {(o.center[0], o.center[1]): o.size[2] for o in scn.obstacles}
    assert heights[(-6.0, -8.0)] == 8.0 and heights[(6.0, 0.0)] == 5.0
    assert [(p.speed_m_s, p.turn_rate_rad_s) for p in scn.target.phases] == [
        (1.1, -0.08), (1.8, -0.43), (1.5, 0.65), (1.5, 0.5)]
    assert math.isinf(scn.target.phases[-1].duration_s)
    assert len(load_scenario("paper-light").obstacles) == 4


def test_builtin_big_world_is_the_paper_world_open_and_fenced_at_3_km() -> None:
    # PX4-style examples fly tens to hundreds of metres from PX4's default home, which is
    # the paper world's origin: the same origin, spawns and target, no obstacles.
    big, paper = load_scenario("big"), load_scenario("paper")
    assert "big" in builtin_scenarios()
    assert big.workspace.min == (-3000.0, -3000.0, 0.0) and big.workspace.max == (3000.0, 3000.0, 200.0)
    assert big.obstacles == []
    assert (big.origin, big.spawns, big.target) == (paper.origin, paper.spawns, paper.target)


def test_load_from_path(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text(MINIMAL)
    assert load_scenario(p).name == "unnamed"
    assert load_scenario(str(p)).workspace.max == (5.0, 5.0, 5.0)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("spawns = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]", "at least 1.5 m apart"),
        ("spawns = [[9.0, 0.0, 0.0]]", "inside the workspace"),
        ('spawns = [[0.0, 0.0, 0.5]]\n[[obstacles]]\nkind = "sphere"\ncenter = [0.0, 0.0, 0.5]\nradius = 1.0',
         "inside an obstacle"),
        ('[[obstacles]]\nkind = "sphere"\ncenter = [0.0, 0.0, 0.5]\nradius = -1.0', "radius"),
        ('[[obstacles]]\nkind = "cone"\ncenter = [0.0, 0.0, 0.5]', "cone"),
        ('[[obstacles]]\nkind = "box"\ncenter = [0.0, 0.0]\nsize = [1.0, 1.0, 1.0]', "length 3"),
        ("colour = 3", "unknown field `colour`"),
    ],
)
def test_invalid_scenarios_name_the_key(extra: str, message: str) -> None:
    head, tail = MINIMAL.split("[target]")
    text = ("" if extra.startswith("[[") else extra + "\n") + head + (extra + "\n" if extra.startswith("[[")
                                                                      else "") + "[target]" + tail
    with pytest.raises(ScenarioError, match=r"my\.toml") as err:
        parse_scenario(text, "my.toml")
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[workspace]\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, -1.0, 1.0]", "min must be below max"),
        ("[workspace\n", "not valid TOML"),
        (MINIMAL.replace("inf", "-1.0"), "duration_s"),
        (MINIMAL.replace("start = [0.0, 0.0]", "waypoints = [[0.0, 0.0, 0.0]]"), "exactly one of"),
        (MINIMAL.replace("start = [0.0, 0.0]", "start = [50.0, 0.0]"), "target.start"),
        (MINIMAL + "[[target.phases]]\nduration_s = 1.0\nspeed_m_s = 1.0\nturn_rate_rad_s = 0.0\n",
         "only the last phase"),
    ],
)
def test_invalid_scenarios_more(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text, "x.toml")
    assert message in str(err.value)


def test_unknown_builtin_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="unknown scenario 'mars'"):
        load_scenario("mars")
    with pytest.raises(ScenarioError, match="cannot be read"):
        load_scenario(tmp_path / "missing.toml")


def test_signed_distances() -> None:
    s = Sphere(center=(0.0, 0.0, 0.0), radius=1.0)
    assert signed_distance(s, [[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]).tolist() == [1.0, -1.0]
    c = Cylinder(center=(0.0, 0.0, 1.0), radius=0.5, height=2.0)
    np.testing.assert_allclose(signed_distance(c, [[1.5, 0.0, 1.0], [0.0, 0.0, 3.0], [0.0, 0.0, 1.0]]),
                               [1.0, 1.0, -0.5])
    b = Box(center=(0.0, 0.0, 0.0), size=(2.0, 2.0, 2.0))
    np.testing.assert_allclose(signed_distance(b, [[2.0, 2.0, 1.0], [0.0, 0.0, 0.5]]), [math.sqrt(2), -0.5])
    scn = load_scenario("paper")
    assert scn.obstacle_distance([6.0, 0.0, 1.0]) < 0
    assert scn.workspace.contains([0.0, 0.0, 1.0]) and not scn.workspace.contains([0.0, 0.0, 11.0])
    np.testing.assert_allclose(scn.workspace.clamp([20.0, -20.0, -1.0]), [15.0, -15.0, 0.0])


def test_origin_geodetic_is_pxs_projection_about_it() -> None:
    from protocol.frames import geodetic_to_ned, ned_to_enu
    from protocol.world import Origin

    o = Origin(lat_deg=47.4, lon_deg=8.5, alt_m=488.0)
    assert o.geodetic((0.0, 0.0, 0.0)) == pytest.approx((47.4, 8.5, 488.0))
    lat, lon, alt = o.geodetic((120.0, -35.0, 7.5))
    assert lat < 47.4 and lon > 8.5 and alt == pytest.approx(495.5)
    back = ned_to_enu(geodetic_to_ned((lat, lon, alt), o.lat_deg, o.lon_deg, o.alt_m))
    assert back == pytest.approx([120.0, -35.0, 7.5], abs=1e-6)
