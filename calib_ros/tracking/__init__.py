"""Rigid-body tracking: markers, bodies, rigid fits, kinematics, the trackers and the API."""

from calib_ros.tracking.api import BodyTrack, TrackRun, track_bag

__all__ = ["BodyTrack", "TrackRun", "track_bag"]
