"""Shared pieces of the ROS tests: the sample bag, its frames, waiting for messages and services."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image

from calib_ros.io.bags import iter_raw
from calib_ros.io.truth import Truth, read_truth
from calib_ros.ros.scripting import RosSession

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "bags" / "stereo_chessboard"


def sample_bag(tmp_factory: pytest.TempPathFactory) -> Path:
    """The committed sample calibration bag, or (before it exists) one rendered here."""
    if (SAMPLE / "truth.yaml").exists():
        return SAMPLE
    from calib_ros.core.targets import chessboard
    from calib_ros.io.bags import write_image_bag
    from calib_ros.io.truth import write_truth
    from calib_ros.synth.rig import default_rig
    from calib_ros.synth.scenes import calibration_scene

    cached = tmp_factory.getbasetemp() / "rendered_sample" / "stereo_chessboard"
    if (cached / "truth.yaml").exists():  # rendered by another module of this run
        return cached
    cached.parent.mkdir(exist_ok=True)
    scene = calibration_scene(default_rig(), chessboard(9, 6, 0.025), n_frames=60, seed=1)
    return write_image_bag(cached, scene.records(),
                           extra_files={"truth.yaml": write_truth(scene.truth())})


def truth_of(bag: Path) -> Truth:
    return read_truth(bag / "truth.yaml")


def board_parameters(truth: Truth) -> dict[str, Any]:
    b = truth.board
    params: dict[str, Any] = {"board": str(b["type"]), "cols": int(b["cols"]),
                              "rows": int(b["rows"]), "square": float(b["square"])}
    if "marker" in b:
        params["marker"] = float(b["marker"])
    if "dictionary" in b:
        params["dictionary"] = str(b["dictionary"])
    return params


def image_frames(bag: Path, truth: Truth) -> list[tuple[Image, Image]]:
    """(left, right) Image messages of the bag, in order."""
    left_t, right_t = truth.topics["left"], truth.topics["right"]
    lefts: list[Image] = []
    rights: list[Image] = []
    for raw in iter_raw(bag, [left_t, right_t]):
        msg = deserialize_message(raw.data, Image)
        (lefts if raw.topic == left_t else rights).append(msg)
    return list(zip(lefts, rights, strict=False))


def call(session: RosSession, node: Node, srv_type: Any, name: str, request: Any,
         timeout_s: float = 60.0) -> Any:
    """Call a service through the graph and spin until its answer."""
    client = node.create_client(srv_type, name)
    assert session.spin_until(client.service_is_ready, timeout_s=10), f"{name} not available"
    future = client.call_async(request)
    assert session.spin_until(future.done, timeout_s=timeout_s), f"{name} did not answer"
    node.destroy_client(client)
    return future.result()


def feed(session: RosSession, publish: Callable[[], None], received: Callable[[], int],
         expected: int, idle: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Publish, then spin until ``expected`` messages arrived and the consumer is idle."""
    publish()
    session.spin_until(lambda: received() >= expected and idle(), timeout_s=timeout_s)


class Feeder:
    """Publishes Image messages to a node (calibrator or tracker) under ``namespace`` and
    waits until it has taken each one (``node.ready_for(count)``)."""

    def __init__(self, session: RosSession, node: Any, *, best_effort: bool = False,
                 namespace: str = "/stereo", depth: int = 10, timeout_s: float = 20.0) -> None:
        self.session, self.node, self.timeout_s = session, node, timeout_s
        helper = session.node(f"feeder_{len(session.nodes)}")
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT if best_effort
                         else ReliabilityPolicy.RELIABLE)
        self.pubs = {side: helper.create_publisher(Image, f"{namespace}/{side}/image_raw", qos)
                     for side in ("left", "right")}
        assert session.spin_until(
            lambda: all(p.get_subscription_count() for p in self.pubs.values()), timeout_s=5)
        self.sent = 0

    def send(self, side: str, msg: Image) -> None:
        self.pubs[side].publish(msg)
        self.sent += 1
        assert self.session.spin_until(lambda: self.node.ready_for(self.sent),
                                       timeout_s=self.timeout_s), \
            f"message {self.sent} never arrived"

    def pair(self, left: Image, right: Image) -> None:
        self.send("left", left)
        self.send("right", right)
