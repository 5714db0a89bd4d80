"""Formation graphs: rigidity, Henneberg construction, shapes and their errors."""

from __future__ import annotations

import numpy as np
import pytest

from control import (
    Formation,
    InvalidShape,
    complete_graph,
    minimally_rigid_graph,
    regular_polygon,
    rigidity_rank,
)


@pytest.mark.parametrize("n", [3, 4, 5, 6, 10])
def test_minimally_rigid_graph_has_2n_minus_3_edges_and_is_rigid(n: int) -> None:
    """Henneberg: 2n-3 edges (Eq. 2.10) and a rigidity matrix of rank 2n-3."""
    pts = regular_polygon(n, 2.0)
    edges = minimally_rigid_graph(pts)
    assert len(edges) == 2 * n - 3 and len(set(edges)) == len(edges)
    assert rigidity_rank(pts, edges) == 2 * n - 3
    assert rigidity_rank(pts, complete_graph(n)) == 2 * n - 3


def test_polygon_sides_and_two_robot_line() -> None:
    """Regular polygon of side s; two robots make a line of length s."""
    f = Formation.polygon(5, 1.5, graph="complete")
    side = [np.hypot(*(f.offsets[i] - f.offsets[(i + 1) % 5])) for i in range(5)]
    assert side == pytest.approx([1.5] * 5)
    assert len(f.edges) == 10
    two = Formation.polygon(2, 3.0)
    assert two.line and two.distances == pytest.approx([3.0])


def test_collinear_shape_is_marked_as_a_line() -> None:
    """Three collinear robots are rigid as a graph but flagged for line features."""
    f = Formation.from_offsets(np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]))
    assert f.line


@pytest.mark.parametrize(
    ("edges", "message"),
    [
        (((0, 1), (1, 2), (2, 3), (0, 3)), "flexible"),  # a square without diagonal
        (((0, 1), (1, 2), (2, 3), (0, 2), (0, 4)), "edge"),  # robot 4 does not exist
    ],
)
def test_flexible_or_bad_graphs(edges: tuple, message: str) -> None:
    """A flexible graph is an error that says so."""
    with pytest.raises(InvalidShape, match=message):
        Formation.from_graph(regular_polygon(4, 2.0), edges)


def test_distances_no_shape_can_have() -> None:
    """1, 1, 3 breaks the triangle inequality; the error says which distances."""
    with pytest.raises(InvalidShape, match="triangle inequality"):
        Formation.from_distances(3, ((0, 1), (1, 2), (0, 2)), np.array([1.0, 1.0, 3.0]))
    with pytest.raises(InvalidShape, match="the others force"):  # a square's diagonals
        Formation.from_distances(
            4,
            ((0, 1), (1, 2), (2, 3), (0, 3), (0, 2), (1, 3)),
            np.array([2.0, 2.0, 2.0, 2.0, 2.83, 3.5]),
        )
    f = Formation.from_distances(3, ((0, 1), (1, 2), (0, 2)), np.array([2.0, 2.0, 2.0]))
    assert sorted(f.distances) == pytest.approx([2.0, 2.0, 2.0])


def test_bad_offsets() -> None:
    """Coinciding or non-finite mounting points are refused."""
    with pytest.raises(InvalidShape, match="coincide"):
        Formation.from_offsets(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]]))
    with pytest.raises(InvalidShape, match="finite"):
        Formation.from_offsets(np.array([[0.0, np.nan], [1.0, 0.0]]))
