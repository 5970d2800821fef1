"""Graph structures, instance enumeration and psi on hand-computed geometry."""

from __future__ import annotations

import numpy as np
import pytest
from covgs_perception.learn import graphs
from covgs_shared.task import ConstraintSpec

PP = ConstraintSpec("point_to_point", "hammer.face_center", "nail.top")
PAR = ConstraintSpec("parallel", "hammer.head_axis", "nail.axis")
PL = ConstraintSpec("point_to_line", "hammer.face_center", "nail.axis")
COL = ConstraintSpec("collinear", "hammer.head_axis", "nail.axis")


def test_pp_error_is_target_minus_tool() -> None:
    xy = np.array([[1.0, 2.0], [4.0, 6.0]])
    e = graphs.instance_errors(PP, xy, np.array([[0, 1], [1, 0]]))
    np.testing.assert_allclose(e, [[3.0, 4.0], [-3.0, -4.0]])
    assert np.linalg.norm(e[0]) == pytest.approx(5.0)


def test_parallel_error_is_the_sine_of_the_angle() -> None:
    xy = np.array([[0, 0], [10, 0], [0, 5], [10, 5], [0, 0], [0, 10], [0, 0], [7, 7],
                   [3, 3], [-4, -4]], float)
    inst = np.array([[0, 1, 2, 3],   # parallel
                     [0, 1, 4, 5],   # perpendicular
                     [0, 1, 6, 7],   # 45 degrees
                     [6, 7, 8, 9]])  # the same direction, listed the other way round
    e = graphs.instance_errors(PAR, xy, inst)[:, 0]
    assert e[0] == pytest.approx(0.0, abs=1e-12)
    assert abs(e[1]) == pytest.approx(1.0)
    assert abs(e[2]) == pytest.approx(np.sqrt(0.5))
    assert e[3] == pytest.approx(0.0, abs=1e-12)
    # swapping the points of either line keeps the sign (canonical orientation); exactly
    # perpendicular lines are where the sign of the sine switches, so they are left out
    swapped = graphs.instance_errors(PAR, xy, inst[:, [1, 0, 3, 2]])[:, 0]
    np.testing.assert_allclose(swapped[[0, 2, 3]], e[[0, 2, 3]], atol=1e-12)


def test_point_to_line_and_collinear_are_pixel_distances() -> None:
    xy = np.array([[3.0, 5.0], [0.0, 0.0], [10.0, 0.0], [2.0, -2.0], [8.0, 4.0]])
    d = graphs.instance_errors(PL, xy, np.array([[0, 1, 2]]))[0, 0]
    assert abs(d) == pytest.approx(5.0)
    c = graphs.instance_errors(COL, xy, np.array([[1, 2, 3, 4]]))[0]
    np.testing.assert_allclose(np.abs(c), [2.0, 4.0])


def test_structures() -> None:
    ll = graphs.structure("line_to_line")
    assert ll.n_nodes == 4 and ll.groups == ((0, 1), (2, 3))
    assert list(ll.roles) == [0, 0, 1, 1]
    # K2,2 between the lines, both directions, plus the two inner edges
    outer = {(a, b) for a, b, t in ll.edges if t == graphs.OUTER}
    assert outer == {(a, b) for a in (0, 1) for b in (2, 3)} | {(b, a) for a in (0, 1)
                                                                for b in (2, 3)}
    # swapping a line's two points maps the edge set (with types) onto itself
    for perm in ([1, 0, 2, 3], [0, 1, 3, 2]):
        p = np.array(perm)
        edges = {tuple(e) for e in ll.edges}
        assert {(int(p[a]), int(p[b]), int(t)) for a, b, t in ll.edges} == edges
    pp = graphs.structure("point_to_point")
    assert pp.n_nodes == 2 and len(pp.edges) == 2
    with pytest.raises(ValueError, match="unknown constraint kind"):
        graphs.structure("conic")


def test_enumeration_counts() -> None:
    n = 6
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (n, 2))
    pp = graphs.exhaustive_instances("point_to_point", n, xy, 0.0)
    assert len(pp) == n * (n - 1) and (pp[:, 0] != pp[:, 1]).all()
    lines = graphs.lines_among(np.arange(n), xy, 0.0)
    assert len(lines) == n * (n - 1) // 2
    ll = graphs.exhaustive_instances("line_to_line", n, xy, 0.0)
    # ordered pairs of disjoint unordered pairs: C(6,2) * C(4,2)
    assert len(ll) == 15 * 6
    assert all(len(set(r)) == 4 for r in ll.tolist())
    far = graphs.lines_among(np.arange(n), np.array([[0, 0], [1, 0], [50, 0], [0, 50], [9, 9],
                                                     [99, 99]], float), 20.0)
    assert all(np.hypot(*(np.array([[0, 0], [1, 0], [50, 0], [0, 50], [9, 9], [99, 99]])[a]
                          - np.array([[0, 0], [1, 0], [50, 0], [0, 50], [9, 9], [99, 99]])[b]))
               >= 20 for a, b in far)


def test_orient_lines_lists_points_down_the_image() -> None:
    px = np.array([[5.0, 9.0], [5.0, 1.0], [0.0, 0.0], [0.0, 3.0]])
    out = graphs.orient_lines(px, "line_to_line")
    np.testing.assert_allclose(out, [[5, 1], [5, 9], [0, 0], [0, 3]])
