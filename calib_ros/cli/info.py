"""``calib-ros info PATH [--json]``: what a bag holds.

Topics with type, message count, rate ((count - 1) / bag duration, from log
times) and (for image topics, from the first message) size and encoding; the
bag's duration; and, when a ``truth.yaml`` lies in or beside the bag, its
summary (board, camera matrix of each side, baseline). truth.yaml is read with
the package's one safe YAML loader (``io.yaml_util``), tolerant of its layout, so this
verb does not depend on the renderer's reader.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import yaml

from calib_ros.core.errors import BagError, CalibError
from calib_ros.io.bags import BagInfo, decode_image, iter_raw, open_bag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``calib-ros info``."""
    parser.add_argument("path", type=Path,
                        help="rosbag2 folder (metadata.yaml + .mcap/.db3) or bare .mcap file")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")


def _first_images(path: Path, info: BagInfo) -> dict[str, dict[str, Any]]:
    """Size and encoding of the first message of each image topic."""
    wanted = set(info.image_topics)
    found: dict[str, dict[str, Any]] = {}
    if not wanted:
        return found
    for raw in iter_raw(path, sorted(wanted)):
        if raw.topic in found:
            continue
        try:
            image = decode_image(raw.data, raw.msgtype)
        except CalibError as err:  # report an undecodable first image, go on
            found[raw.topic] = {"error": str(err)}
        else:
            found[raw.topic] = {"width": image.image_size[0], "height": image.image_size[1],
                                "encoding": image.encoding}
        if len(found) == len(wanted):
            break
    return found


def _find(obj: Any, names: tuple[str, ...], depth: int = 0) -> Any:
    """First value stored under one of ``names`` (depth-first, a few levels deep)."""
    if depth > 4:
        return None
    if isinstance(obj, dict):
        for name in names:
            if name in obj:
                return obj[name]
        for value in obj.values():
            hit = _find(value, names, depth + 1)
            if hit is not None:
                return hit
    return None


def _matrix(value: Any) -> list[list[float]] | None:
    if isinstance(value, dict):
        value = value.get("data")
    try:
        flat = [float(x) for row in value for x in (row if isinstance(row, list) else [row])]
    except (TypeError, ValueError):
        return None
    return [flat[0:3], flat[3:6], flat[6:9]] if len(flat) == 9 else None


def truth_summary(bag_path: Path) -> dict[str, Any] | None:
    """Summary of the truth.yaml in or beside ``bag_path``; None when there is none.

    Raises:
        BagError: the truth.yaml exists but is not valid YAML.
    """
    folder = bag_path if bag_path.is_dir() else bag_path.parent
    path = folder / "truth.yaml"
    if not path.exists():
        return None  # (a FIFO or folder there is refused by the loader, never waited on)
    from calib_ros.io.yaml_util import load_yaml_file

    data = load_yaml_file(path, error=BagError)  # the one safe loader (no alias bombs)
    summary: dict[str, Any] = {"file": str(path)}
    if not isinstance(data, dict):
        return summary
    summary["keys"] = sorted(str(k) for k in data)
    board = _find(data, ("board", "target", "pattern"))
    if board is not None:
        summary["board"] = board
    for side in ("left", "right"):
        cam = _find(data, (side, f"{side}_camera", f"camera_{side}"))
        k = _matrix(_find(cam, ("K", "k", "camera_matrix"))) if cam is not None else None
        if k is not None:
            summary[f"K_{side}"] = k
    baseline = _find(data, ("baseline_m", "baseline"))
    if baseline is None:
        t = _find(data, ("T", "T_right_left_t", "translation"))
        try:
            baseline = math.sqrt(sum(float(x) ** 2 for x in t)) if t is not None else None
        except (TypeError, ValueError):
            baseline = None
    if baseline is not None:
        try:
            summary["baseline_m"] = float(baseline)
        except (TypeError, ValueError):
            summary["baseline_m"] = baseline
    return summary


def gather(path: Path) -> dict[str, Any]:
    """Everything ``info`` prints, as plain data.

    Raises:
        BagError: bad or corrupt bag (see ``calib_ros.io.bags``).
    """
    info = open_bag(path)
    images = _first_images(path, info)
    duration_s = info.duration_ns * 1e-9
    topics = []
    for name, topic in sorted(info.topics.items()):
        msgtype, count = topic.msgtype, topic.count
        entry: dict[str, Any] = {"name": name, "type": msgtype, "count": count,
                                 "rate_hz": (count - 1) / duration_s if duration_s > 0
                                 and count > 1 else None}
        entry.update(images.get(name, {}))
        topics.append(entry)
    return {"path": str(path), "storage": info.storage, "start_ns": info.start_ns,
            "end_ns": info.end_ns, "duration_s": duration_s, "topics": topics,
            "truth": truth_summary(path)}


def _format(report: dict[str, Any]) -> str:
    lines = [f"bag:      {report['path']} ({report['storage']})",
             f"duration: {report['duration_s']:.3f} s",
             f"topics:   {len(report['topics'])}"]
    for t in report["topics"]:
        rate = f"{t['rate_hz']:.2f} Hz" if t["rate_hz"] is not None else "- Hz"
        line = f"  {t['name']}  {t['type']}  {t['count']} msgs  {rate}"
        if "width" in t:
            line += f"  {t['width']}x{t['height']} {t['encoding']}"
        elif "error" in t:
            line += f"  (first image unreadable: {t['error']})"
        lines.append(line)
    truth = report["truth"]
    if truth is None:
        lines.append("truth:    none")
    else:
        lines.append(f"truth:    {truth['file']}")
        if "keys" in truth:
            lines.append(f"  keys: {', '.join(truth['keys'])}")
        if "board" in truth:
            board = yaml.safe_dump(truth["board"], default_flow_style=True, width=1000).strip()
            lines.append(f"  board: {board}")
        for side in ("left", "right"):
            k = truth.get(f"K_{side}")
            if k is not None:
                lines.append(f"  K {side}: fx={k[0][0]:.3f} fy={k[1][1]:.3f} "
                             f"cx={k[0][2]:.3f} cy={k[1][2]:.3f}")
        if "baseline_m" in truth:
            lines.append(f"  baseline: {truth['baseline_m']} m")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the report; 0 on success (bad input raises BagError, exit 1 in cli.main)."""
    report = gather(Path(args.path))
    print(json.dumps(report, indent=2, default=str) if args.json else _format(report))
    return 0


__all__ = ["add_arguments", "gather", "run", "truth_summary"]
