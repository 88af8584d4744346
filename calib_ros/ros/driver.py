"""Hand a calibration to the camera driver: its set_camera_info services, asynchronously.

Never required and never blocking: a 10 Hz timer waits (up to a timeout) for each
service to appear, then ``call_async``; the answer arrives in a done callback.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

from rclpy.client import Client
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo
from sensor_msgs.srv import SetCameraInfo


def commit_camera_info(node: Node, clients: Mapping[str, Client], infos: Mapping[str, CameraInfo],
                       *, timeout_s: float, on_result: Callable[[str, str], None]) -> None:
    """Send ``infos[side]`` through ``clients[side]`` for each side, without blocking.

    Args:
        node: the node whose timer and logger are used.
        clients: side -> SetCameraInfo client of the driver.
        infos: side -> the CameraInfo to send.
        timeout_s: how long to wait for a service to appear.
        on_result: called with (side, "ok" | "refused: <why>" | "no service").
    """
    deadline = time.monotonic() + timeout_s
    todo = {side: c for side, c in clients.items() if side in infos}
    log = node.get_logger()

    def done(side: str, client: Client, future: Any) -> None:
        response = future.result()
        if response is not None and response.success:
            on_result(side, "ok")
            log.info(f"commit_to_driver: {client.srv_name} accepted the {side} calibration")
        else:
            why = response.status_message if response is not None else "no response"
            on_result(side, f"refused: {why}")
            log.warning(f"commit_to_driver: {client.srv_name} refused the {side} "
                        f"calibration: {why}")

    def attempt() -> None:
        for side, client in list(todo.items()):
            if client.service_is_ready():
                del todo[side]
                future = client.call_async(SetCameraInfo.Request(camera_info=infos[side]))
                future.add_done_callback(lambda f, s=side, c=client: done(s, c, f))
        if todo and time.monotonic() > deadline:
            for side, client in todo.items():
                on_result(side, "no service")
                log.warning(f"commit_to_driver: service {client.srv_name} did not appear "
                            f"within {timeout_s} s; the {side} calibration was not sent to "
                            "the driver (use the save service to keep it)")
            todo.clear()
        if not todo:
            timer.cancel()
            node.destroy_timer(timer)

    timer = node.create_timer(0.1, attempt)


__all__ = ["commit_camera_info"]
