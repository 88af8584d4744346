"""Bodies: model points from marker definitions, YAML mapping round trip, validation errors."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.tracking.bodies import (
    FiducialMarker,
    bodies_from_mapping,
    bodies_to_mapping,
    dot_distance_separation,
    make_dot_body,
    make_fiducial_body,
)
from calib_ros.tracking.tracker import load_bodies


def _aruco(ids: list[int], *, dictionary: str = "DICT_4X4_50", points: str = "center") -> dict:
    return {"name": "b", "kind": "aruco", "dictionary": dictionary, "marker_size": 0.04,
            "points": points,
            "markers": [{"id": i, "position": [0.05 * (k % 2), 0.05 * (k // 2), 0.0]}
                        for k, i in enumerate(ids)]}


def test_fiducial_corners_follow_marker_pose_and_origin_offset() -> None:
    R = rotvec_to_matrix([0.0, 0.3, 0.0])
    m = FiducialMarker(7, np.array([0.1, 0.0, 0.02]), R)
    body = make_fiducial_body("b", [m], dictionary="DICT_4X4_50", marker_size_m=0.04,
                              point_mode="corners", origin_offset_m=np.array([0.1, 0.0, 0.0]))
    assert body.point_ids.tolist() == [28, 29, 30, 31]
    # corner 0 is the top-left of the printed marker: (-s/2, -s/2, 0) in the marker frame
    expected = R @ np.array([-0.02, -0.02, 0.0]) + np.array([0.1, 0.0, 0.02]) - [0.1, 0, 0]
    np.testing.assert_allclose(body.points[0], expected, atol=1e-15)
    np.testing.assert_allclose(body.points.mean(axis=0), [0.0, 0.0, 0.02], atol=1e-15)


def test_mapping_round_trip_keeps_points_and_ids() -> None:
    data = {"bodies": [_aruco([3, 4, 5]),
                       {"name": "w", "kind": "dots", "diameter": 0.01, "polarity": "dark",
                        "markers": [[0, 0, 0], [0.1, 0, 0], [0, 0.07, 0]],
                        "origin_offset": [0.01, 0.0, 0.0]}]}
    bodies = bodies_from_mapping(data)
    again = bodies_from_mapping(bodies_to_mapping(bodies))
    for a, b in zip(bodies, again, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-12)
        assert a.point_ids.tolist() == b.point_ids.tolist()
        assert (a.kind, a.polarity, a.dictionary) == (b.kind, b.polarity, b.dictionary)
    assert bodies[1].points[0].tolist() == [-0.01, 0.0, 0.0]


def test_config_example_loads(repo_root) -> None:
    bodies = load_bodies(repo_root / "config" / "bodies.yaml")
    assert [(b.name, b.kind, len(b)) for b in bodies] == [("pendulum", "aruco", 4),
                                                          ("wand", "dots", 4)]
    assert dot_distance_separation(bodies[1]) > 0.01


@pytest.mark.parametrize(("data", "match"), [
    ({"bodies": [_aruco([1, 1, 2])]}, r"duplicate marker ids \[1\]"),
    ({"bodies": [_aruco([1, 2])]}, r"2 model points; a full pose needs at least 3"),
    ({"bodies": [_aruco([1, 2, 3], dictionary="DICT_9X9_7")]}, r"unknown ArUco dictionary"),
    ({"bodies": [_aruco([1, 2, 99])]}, r"marker ids \[99\] are not in DICT_4X4_50"),
    ({"bodies": [_aruco([1, 2, 3]), {**_aruco([3, 4, 5]), "name": "c"}]},
     r"duplicate marker id 3 .* on bodies 'b' and 'c'"),
    ({"bodies": [{"name": "w", "kind": "dots", "markers": [[0, 0, 0], [0.1, 0, 0],
                                                            [0.2, 0, 0]]}]}, r"collinear"),
    ({"bodies": [{"name": "w", "kind": "laser", "markers": []}]}, r"unknown kind 'laser'"),
    ({"bodies": [{**_aruco([1, 2, 3]), "colour": "red"}]}, r"unknown keys \['colour'\]"),
    ({"bodys": []}, r"must be a mapping with a list 'bodies'"),
])
def test_invalid_bodies_are_refused_with_clear_errors(data: dict, match: str) -> None:
    with pytest.raises(InputError, match=match):
        bodies_from_mapping(data)


def test_bodies_file_with_duplicate_yaml_keys_is_refused(tmp_path) -> None:
    p = tmp_path / "bodies.yaml"
    p.write_text("bodies: []\nbodies: []\n")
    with pytest.raises(InputError, match="duplicate key"):
        load_bodies(p)


def test_coincident_dots_are_refused() -> None:
    with pytest.raises(InputError, match="less than their diameter"):
        make_dot_body("w", np.array([[0, 0, 0], [0.001, 0, 0], [0, 0.1, 0], [0.1, 0, 0]]),
                      diameter_m=0.01)
