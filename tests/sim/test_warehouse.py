"""The map grid: inflation, blocked points and why, snapping, reachability."""

from __future__ import annotations

import numpy as np
import pytest

from sim import MapError, MapSpec, Warehouse


@pytest.fixture
def one_aisle_map() -> Warehouse:
    """A 20 x 10 map with one rack row across the middle, a gap at the right end."""
    spec = MapSpec(width=20, height=10, resolution=0.25, racks=[(0.0, 4.5, 16.0, 5.5)])
    return Warehouse.from_spec(spec, inflation=0.5)


def test_racks_are_inflated_by_the_radius(one_aisle_map: Warehouse) -> None:
    """No free cell centre lies within the inflation radius of a rack."""
    xs, ys = one_aisle_map.cell_centers()
    free = one_aisle_map.free.ravel()
    dx = np.maximum(np.maximum(0.0 - xs, 0.0), xs - 16.0)
    dy = np.maximum(np.maximum(4.5 - ys, 0.0), ys - 5.5)
    clearance = np.hypot(dx, dy)
    assert np.all(clearance[free] > 0.5)
    # and cells clear of rack and walls are all free: nothing else is blocked
    walls_ok = (xs >= 0.5) & (xs <= 19.5) & (ys >= 0.5) & (ys <= 9.5)
    assert np.all(free[(clearance > 0.5) & walls_ok])


@pytest.mark.parametrize(
    ("point", "reason"),
    [
        ((8.0, 5.0), "inside rack 0"),  # in the rack itself
        ((8.0, 4.2), "closer than the robot radius"),  # in its inflation
        ((25.0, 2.0), "off the map"),  # beyond the width
        ((0.2, 2.0), "edge"),  # closer to the wall than the radius
        ((float("nan"), 2.0), "not a finite point"),  # not a number
    ],
)
def test_blocked_points_say_why(
    one_aisle_map: Warehouse, point: tuple[float, float], reason: str
) -> None:
    """cell_of raises MapError naming the point, the caller's label and the reason."""
    with pytest.raises(MapError) as info:
        one_aisle_map.cell_of(point, "task t7 pickup")
    assert reason in str(info.value)
    assert str(info.value).startswith("task t7 pickup (")


def test_free_point_near_a_blocked_cell_snaps_to_a_free_cell(
    one_aisle_map: Warehouse,
) -> None:
    """A point free in continuous space gets a free cell even if its own cell is not."""
    cell = one_aisle_map.cell_of((8.0, 3.99))
    iy, ix = divmod(cell, one_aisle_map.nx)
    assert one_aisle_map.free[iy, ix]


def test_sealed_region_is_unreachable() -> None:
    """A wall across the map splits free space in two components."""
    spec = MapSpec(width=10, height=10, resolution=0.25, racks=[(4.0, 0.0, 5.0, 10.0)])
    wh = Warehouse.from_spec(spec, inflation=0.3)
    left, right, left2 = wh.cell_of((1, 5)), wh.cell_of((8, 5)), wh.cell_of((2, 2))
    assert wh.reachable(left, left2)
    assert not wh.reachable(left, right)


def test_cells_of_many_points_match_one_by_one(one_aisle_map: Warehouse) -> None:
    """The batched cell lookup gives each point the cell (snapped or not) the
    single lookup gives it, and the same error for a bad one."""
    wh = one_aisle_map
    rng = np.random.default_rng(5)
    pts = rng.uniform([0, 0], [wh.width, wh.height], (2000, 2))
    good = []
    for p in pts:
        try:
            good.append((p, wh.cell_of(p)))
        except MapError:
            continue
    assert 100 < len(good) < len(pts)  # some points were blocked
    got = wh.cells_of(np.array([p for p, _ in good]))
    assert got.tolist() == [c for _, c in good]
    bad = next(p for p in pts if wh.why_blocked(p) is not None)
    with pytest.raises(MapError) as one:
        wh.cell_of(bad, "pickup")
    with pytest.raises(MapError) as many:
        wh.cells_of(np.array([good[0][0], bad]), "pickup")
    assert str(many.value) == str(one.value)
