"""Picture details that can mislead a reader: the GIF's sensor legend and its rays."""

from __future__ import annotations

import pytest

from hybridq import animate
from hybridq.plot import read_sensors
from hybridq.scenario import load_scenario

COLOUR_NAMES = {"0.55": "grey", "gold": "yellow", "darkorange": "orange", "red": "red"}


def test_legend_names_each_reading_with_its_ray_colour():
    legend = animate.reading_legend()
    for reading, colour in enumerate(animate.READING_COLOURS):
        assert f"{reading} {COLOUR_NAMES[colour]}" in legend
    assert "3 red (adjacent)" in legend and "1 yellow (3 cells)" in legend


@pytest.mark.parametrize("heading", range(4))
@pytest.mark.parametrize("cell", [(0, 0), (0, 7), (7, 0), (7, 7), (1, 1), (3, 4)])
def test_rays_stay_on_the_grid(cell, heading):
    scenario = load_scenario("static8")
    if not scenario.is_free(cell):
        pytest.skip("an obstacle cell")
    h, w = scenario.shape
    readings = read_sensors(scenario, cell, heading, [])
    for k, reading in enumerate(readings):
        xs, ys, hit = animate.ray_segment(cell, heading, k, reading, scenario.shape)
        for x, y in zip(xs, ys, strict=True):
            assert -0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5, (k, reading, xs, ys)
        if hit is not None:
            assert (hit[1], hit[0]) == (xs[1], ys[1])


def test_a_ray_inside_the_grid_is_unchanged():
    # facing east from (3, 0) with reading 1 (blocked 3 cells ahead), far from any border
    xs, ys, hit = animate.ray_segment((3, 0), 0, 0, 1, (8, 8))
    assert (xs, ys, hit) == ([0, 3], [3, 3], (3, 3))
