"""What the tracker node shows rviz, Foxglove and people: tf, markers, an annotated image.

- :func:`body_transforms`: one geometry_msgs/TransformStamped per tracked body (parent =
  the world frame, child = ``<prefix><body>``, stamp = the image stamp), for /tf as
  mocap drivers (mocap4r2, vrpn_mocap) publish them;
- :func:`camera_transform`: the left optical frame in the world frame (/tf_static), so
  the bodies and the camera images share one tf tree;
- :func:`body_markers`: visualization_msgs/MarkerArray: per body a sphere at its origin,
  its name, and its accepted points; lost bodies are deleted;
- :func:`annotated_left`: the left image with the triangulated points projected back
  (with their body and point ids) and each tracked body's axes.

Transforms: a world frame given as x_left = R x_world + t (world.yaml) puts the left
camera at R^T, -R^T t in the world (docs/METHODS.md eq. (1), camera centre -R^T t).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion, TransformStamped, Vector3
from numpy.typing import NDArray
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation import matrix_to_quaternion
from calib_ros.io.overlay import draw_tracking
from calib_ros.ros.convert import ns_to_time
from calib_ros.tracking.tracker import FrameResult, WorldFrame

#: Length of the body axes drawn in the annotated image, m.
AXIS_LENGTH_M = 0.05
_POINT_SCALE_M = 0.01


def _transform(parent: str, child: str, stamp_ns: int, R: NDArray[np.float64],
               t: NDArray[np.float64]) -> TransformStamped:
    """Pose of ``child`` in ``parent``: x_parent = R x_child + t (t in m)."""
    msg = TransformStamped()
    msg.header = Header(stamp=ns_to_time(stamp_ns), frame_id=parent)
    msg.child_frame_id = child
    msg.transform.translation = Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2]))
    q = matrix_to_quaternion(np.asarray(R, float))
    msg.transform.rotation = Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                        w=float(q[3]))
    return msg


def body_transforms(result: FrameResult, prefix: str = "") -> list[TransformStamped]:
    """One transform per tracked body of ``result`` (lost bodies: none)."""
    return [_transform(result.frame_id, f"{prefix}{b.name}", result.stamp_ns, b.R_world_body,
                       b.t_world_body)
            for b in result.bodies
            if b.tracked and b.R_world_body is not None and b.t_world_body is not None]


def camera_transform(world: WorldFrame | None, left_frame_id: str,
                     stamp_ns: int = 0) -> TransformStamped | None:
    """The left optical frame in the world frame; None when the world is that frame."""
    if world is None or world.frame_id == left_frame_id:
        return None
    R = world.R_left_world.T
    return _transform(world.frame_id, left_frame_id, stamp_ns, R, -R @ world.t_left_world)


_PALETTE = ((0.9, 0.2, 0.2), (0.2, 0.7, 0.2), (0.2, 0.4, 0.9), (0.9, 0.7, 0.1),
            (0.7, 0.2, 0.8), (0.1, 0.8, 0.8))


def _colour(k: int) -> ColorRGBA:
    r, g, b = _PALETTE[k % len(_PALETTE)]
    return ColorRGBA(r=r, g=g, b=b, a=1.0)


def body_markers(result: FrameResult, prefix: str = "") -> MarkerArray:
    """Markers of every body: sphere and name at the origin, points; DELETE when lost."""
    header = Header(stamp=ns_to_time(result.stamp_ns), frame_id=result.frame_id)
    markers: list[Marker] = []
    for k, b in enumerate(result.bodies):
        ids = (3 * k, 3 * k + 1, 3 * k + 2)
        if not (b.tracked and b.R_world_body is not None and b.t_world_body is not None):
            markers += [Marker(header=header, ns=f"{prefix}{b.name}", id=i,
                               action=Marker.DELETE) for i in ids]
            continue
        t, q = b.t_world_body, matrix_to_quaternion(b.R_world_body)
        pose = Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                    orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                           w=float(q[3])))
        colour = _colour(k)
        markers.append(Marker(header=header, ns=f"{prefix}{b.name}", id=ids[0],
                              type=Marker.SPHERE, action=Marker.ADD, pose=pose,
                              scale=Vector3(x=0.03, y=0.03, z=0.03), color=colour))
        label = Marker(header=header, ns=f"{prefix}{b.name}", id=ids[1],
                       type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, pose=pose,
                       scale=Vector3(x=0.0, y=0.0, z=0.03), color=colour, text=b.name)
        label.pose.position.z -= 0.04
        markers.append(label)
        pts = result.points[result.point_body == k]
        markers.append(Marker(
            header=header, ns=f"{prefix}{b.name}", id=ids[2], type=Marker.SPHERE_LIST,
            action=Marker.ADD, pose=Pose(orientation=Quaternion(w=1.0)),
            scale=Vector3(x=_POINT_SCALE_M, y=_POINT_SCALE_M, z=_POINT_SCALE_M), color=colour,
            points=[Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in pts]))
    return MarkerArray(markers=markers)


def annotated_left(gray: NDArray[np.uint8], result: FrameResult, camera: CameraModel,
                   world: WorldFrame | None, names: Sequence[str]) -> NDArray[np.uint8]:
    """The left image with the points (``body:id``) and the body axes drawn (bgr8).

    Args:
        gray: (H, W) left image.
        result: the frame's result (world frame).
        camera: the left camera.
        world: the world frame (None = the left optical frame).
        names: body names, in the result's order.
    """
    R = np.eye(3) if world is None else world.R_left_world
    t = np.zeros(3) if world is None else world.t_left_world
    uv = camera.project_world(R, t, result.points) if len(result.points) else \
        np.zeros((0, 2))
    labels = [f"{names[b]}:{i}" if b >= 0 else "" for b, i in
              zip(result.point_body, result.point_ids, strict=True)]
    axes: list[tuple[str, NDArray[np.float64]]] = []
    for b in result.bodies:
        if b.tracked and b.R_world_body is not None and b.t_world_body is not None:
            tips = b.t_world_body + AXIS_LENGTH_M * b.R_world_body.T
            axes.append((b.name, camera.project_world(R, t, np.vstack([b.t_world_body, tips]))))
    return draw_tracking(gray, uv, labels, axes)


__all__ = ["AXIS_LENGTH_M", "annotated_left", "body_markers", "body_transforms",
           "camera_transform"]
