"""The package is a correct ament_python package: package.xml, setup.py, colcon build."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent


def _setup_kwargs() -> dict:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "setup":
            return {kw.arg: kw.value for kw in node.keywords}
    raise AssertionError("setup() call not found in setup.py")


def test_package_xml_is_format_3_ament_python_and_matches_setup_py() -> None:
    pkg = parse_package(str(ROOT / "package.xml"))
    assert pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    kwargs = _setup_kwargs()
    import calib_ros

    assert pkg.name == "calib_ros"
    assert pkg.version == calib_ros.__version__
    version_node = kwargs["version"]
    assert isinstance(version_node, ast.Constant) and version_node.value == pkg.version
    execs = {d.name for d in pkg.exec_depends}
    for dep in ("rclpy", "sensor_msgs", "geometry_msgs", "std_msgs", "std_srvs", "tf2_msgs",
                "visualization_msgs", "diagnostic_msgs", "python3-numpy", "python3-scipy",
                "python3-opencv", "python3-zstandard", "python3-lz4", "python3-numba"):
        assert dep in execs, dep
    # Every ROS interface package the code imports is a dependency, and no unused one is.
    imported = set()
    for path in (ROOT / "calib_ros").rglob("*.py"):
        imported |= set(re.findall(r"^\s*from (\w+_(?:msgs|srvs|interfaces))\.",
                                   path.read_text(), re.M))
    declared = {d for d in execs if d.endswith(("_msgs", "_srvs", "_interfaces"))}
    assert imported - declared == set(), imported - declared
    assert declared - imported == set(), declared - imported
    assert "python3-pytest" in {d.name for d in pkg.test_depends}
    assert (ROOT / "resource" / "calib_ros").is_file()


def test_console_scripts_are_declared_and_importable() -> None:
    kwargs = _setup_kwargs()
    scripts = ast.literal_eval(kwargs["entry_points"])["console_scripts"]
    names = {s.split("=")[0].strip(): s.split("=")[1].strip() for s in scripts}
    assert {"calib-ros", "calibrator_node", "tracker_node"} <= set(names)
    import importlib

    for target in names.values():
        module, func = target.split(":")
        tracker = ROOT / "calib_ros" / "ros" / "tracker_node.py"
        if module.endswith("tracker_node") and not tracker.exists():
            continue  # the tracker node lands with its issue
        assert callable(getattr(importlib.import_module(module), func))


def test_core_never_imports_ros() -> None:
    """The math is ROS-free: no rclpy or message package in core, calibration or tracking."""
    forbidden = ("rclpy", "sensor_msgs", "geometry_msgs", "std_msgs", "builtin_interfaces",
                 "rosbags", "stereo_msgs", "diagnostic_msgs")
    paths = [p for sub in ("core", "calibration", "tracking")
             for p in sorted((ROOT / "calib_ros" / sub).glob("*.py"))]
    for path in paths:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for n in names:
                assert n.split(".")[0] not in forbidden, f"{path.name} imports {n}"


def test_code_is_ruff_clean() -> None:
    ruff = shutil.which("ruff", path=str(VENV_BIN)) or shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed")
    proc = subprocess.run([ruff, "check", "calib_ros", "test", "bench", "examples"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.timeout(240)
def test_colcon_builds_the_package_with_console_scripts(tmp_path: Path) -> None:
    colcon = shutil.which("colcon", path=str(VENV_BIN))
    if colcon is None:
        pytest.skip("colcon is not installed in this environment")
    src = tmp_path / "ws" / "src" / "calib_ros"
    src.parent.mkdir(parents=True)
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "install", "log", "__pycache__", "*.egg-info", "bags",
        "demo_output", ".pytest_cache", ".hypothesis", "_data"))
    env = dict(os.environ)
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    proc = subprocess.run([colcon, "build", "--event-handlers", "console_direct-"],
                          cwd=tmp_path / "ws", capture_output=True, text=True, env=env,
                          timeout=220)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    install = tmp_path / "ws" / "install" / "calib_ros"
    for script in ("calib-ros", "calibrator_node", "tracker_node"):
        assert (install / "lib" / "calib_ros" / script).is_file(), script
    share = install / "share"
    assert (share / "calib_ros" / "package.xml").is_file()
    assert (share / "ament_index" / "resource_index" / "packages" / "calib_ros").is_file()
    assert list((share / "calib_ros" / "config").glob("*.yaml"))


def test_committed_sample_bags_stay_under_25_mb() -> None:
    total = sum(p.stat().st_size for p in (ROOT / "bags").rglob("*") if p.is_file())
    assert total < 25 * 1024 * 1024, f"bags/ holds {total / 2**20:.1f} MiB"


#: Which calib_ros packages each package may import (docs/ARCHITECTURE.md): imports point
#: down only, so the graph has no cycle.
_LAYERS: dict[str, set[str]] = {
    "core": set(),
    "io": {"core"},
    "calibration": {"core", "io"},
    "tracking": {"core", "io"},
    "synth": {"core", "io", "calibration", "tracking"},
    "ros": {"core", "io", "calibration", "tracking"},
    "cli": {"core", "io", "calibration", "tracking", "synth"},
}


def test_import_graph_points_down_only() -> None:
    """core <- io <- calibration, tracking <- synth, ros, cli: no arrow back, no cycle."""
    bad = []
    for path in sorted((ROOT / "calib_ros").rglob("*.py")):
        parts = path.relative_to(ROOT / "calib_ros").parts
        if len(parts) < 2:
            continue  # the package's own __init__ / __main__
        pkg = parts[0]
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for n in names:
                if n.startswith("calib_ros.") and n.split(".")[1] not in ({pkg} | _LAYERS[pkg]):
                    bad.append(f"{path.relative_to(ROOT)} imports {n}")
    assert not bad, "\n".join(bad)


def test_every_compiled_kernel_follows_the_conventions() -> None:
    # docs/ARCHITECTURE.md "Compiled kernels": cached, without the GIL, and dividing as numpy
    # does (numba's default raises ZeroDivisionError where numpy gives inf/NaN: a degenerate
    # marker out of a node's frame); a kernel added without them fails here
    import importlib
    import pkgutil

    from numba.core.caching import NullCache
    from numba.core.registry import CPUDispatcher

    import calib_ros

    kernels = {}
    for info in pkgutil.walk_packages(calib_ros.__path__, "calib_ros."):
        if info.name.startswith("calib_ros.ros") or info.name.endswith("__main__"):
            continue  # (the nodes need rclpy; __main__ runs the CLI)
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            if isinstance(value, CPUDispatcher):
                kernels[f"{value.py_func.__module__}.{name}"] = (
                    value.targetoptions, not isinstance(value._cache, NullCache))
    assert len(kernels) > 50, sorted(kernels)
    wrong = {k: o for k, (o, cached) in kernels.items()
             if o.get("error_model") != "numpy" or not cached or not o.get("nogil")}
    assert wrong == {}, wrong
