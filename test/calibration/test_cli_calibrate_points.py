"""``calib-ros calibrate-points``: CSV in, camera YAML + JSON out, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_core_trihedral import SIZE, scene

from calib_ros.cli.main import main


def write_csv(path: Path, labels, uv, obj, *, header: bool = True) -> Path:
    lines = ["# hand-clicked trihedral corners", "plane,u,v,X,Y,Z"] if header else []
    lines += [f"{lab},{p[0]:.0f},{p[1]:.0f},{X[0]:.4f},{X[1]:.4f},{X[2]:.4f}"
              for lab, p, X in zip(labels, uv, obj, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_json(capsys, *argv: str) -> dict:
    assert main(["calibrate-points", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)  # exactly one JSON object: json.loads rejects trailing data


def test_trihedral_csv_calibrates_and_writes_the_camera_yaml(tmp_path: Path, capsys) -> None:
    _, R, t, obj, labels, _, clicked = scene(seed=0)
    csv = write_csv(tmp_path / "points.csv", labels, clicked, obj)
    out = tmp_path / "out"
    res = run_json(capsys, str(csv), "--method", "trihedral", "--image-size", "640", "480",
                   "--out", str(out))
    K = np.array(res["K"])
    for name, (r, c), true in [("fx", (0, 0), 820.0), ("fy", (1, 1), 805.0),
                               ("cx", (0, 2), 318.0), ("cy", (1, 2), 243.0)]:
        assert abs(K[r, c] - true) < 3 * res["sigma"][name]
    assert np.linalg.norm(np.array(res["camera_position"]) - (-R.T @ t)) < 0.01
    assert set(res["per_plane"]) == {"XY", "XZ", "YZ"} and res["max_px"] >= res["rms_px"]
    assert {"method", "rms_px", "max_px", "K", "D", "R", "t", "camera_position", "per_plane",
            "sigma"} <= set(res)
    cam = yaml.safe_load((out / "camera.yaml").read_text())
    assert (cam["image_width"], cam["image_height"]) == SIZE
    assert np.allclose(np.reshape(cam["camera_matrix"]["data"], (3, 3)), K)
    assert json.loads((out / "calibration.json").read_text())["K"] == res["K"]

    dlt = run_json(capsys, str(csv), "--method", "dlt", "--image-size", "640", "480",
                   "--out", str(tmp_path / "dlt"))
    # Same points, same 11 parameters: the same minimum (1e-3 px on K, 1e-6 m position).
    assert np.abs(np.array(dlt["K"]) - K).max() < 1e-3
    assert np.allclose(dlt["camera_position"], res["camera_position"], atol=1e-6)


def test_summary_without_json_and_fix_skew(tmp_path: Path, capsys, caplog) -> None:
    _, _, _, obj, labels, _, clicked = scene(seed=1)
    csv = write_csv(tmp_path / "p.csv", labels, clicked, obj, header=False)
    assert main(["calibrate-points", str(csv), "--fix-skew", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr()
    assert "method trihedral: 147 points" in out.out and "skew 0.000" in out.out
    assert "image size not given" in caplog.text


def _error(tmp_path: Path, capsys, text: str, *extra: str) -> tuple[int, str]:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    code = main(["calibrate-points", str(path), "--out", str(tmp_path / "o"), *extra])
    return code, capsys.readouterr().err.strip()


def _good_rows(drop=None) -> list[str]:
    _, _, _, obj, labels, _, clicked = scene(seed=2)
    return [f"{lab},{p[0]:.0f},{p[1]:.0f},{X[0]:.4f},{X[1]:.4f},{X[2]:.4f}"
            for k, (lab, p, X) in enumerate(zip(labels, clicked, obj, strict=True))
            if drop is None or not drop(k, lab)]


def test_non_numeric_field_names_line_and_column(tmp_path: Path, capsys) -> None:
    rows = _good_rows()
    rows[3] = "XY,101,abc,0.03,0.03,0"
    code, err = _error(tmp_path, capsys, "plane,u,v,X,Y,Z\n" + "\n".join(rows))
    assert code == 1 and err.startswith("error: ") and "\n" not in err
    assert "line 5, column v: 'abc' is not a number" in err


def test_unknown_plane_label_names_the_line(tmp_path: Path, capsys) -> None:
    rows = _good_rows()
    rows[0] = rows[0].replace("XY", "ZX", 1)
    code, err = _error(tmp_path, capsys, "# c\n" + "\n".join(rows))
    assert code == 1 and "line 2: unknown plane label 'ZX'" in err and "--method dlt" in err


def test_too_few_points_on_a_plane(tmp_path: Path, capsys) -> None:
    rows = _good_rows(drop=lambda k, lab: lab == "YZ" and k > 98 + 2)
    code, err = _error(tmp_path, capsys, "\n".join(rows))
    assert code == 2 and "plane YZ has 3 points" in err


def test_collinear_points_on_a_plane(tmp_path: Path, capsys) -> None:
    rows = _good_rows(drop=lambda k, lab: lab == "XZ" and (k - 49) // 7 != 0)
    code, err = _error(tmp_path, capsys, "\n".join(rows))
    assert code == 2 and "7 points of plane XZ are collinear" in err


def test_all_points_on_one_plane(tmp_path: Path, capsys) -> None:
    rows = _good_rows(drop=lambda k, lab: lab != "XY")
    code, err = _error(tmp_path, capsys, "\n".join(rows))
    assert code == 2 and "all 49 points are on plane XY" in err


def test_dlt_on_coplanar_points_and_wrong_field_count(tmp_path: Path, capsys) -> None:
    rows = _good_rows(drop=lambda k, lab: lab != "XY")
    code, err = _error(tmp_path, capsys, "\n".join(rows), "--method", "dlt")
    assert code == 2 and "coplanar" in err and "trihedral or Zhang" in err
    code, err = _error(tmp_path, capsys, "XY,1,2,3\n")
    assert code == 1 and "line 1: expected 6 fields" in err
    code, err = _error(tmp_path, capsys, "# only a comment\n")
    assert code == 1 and "holds no correspondences" in err


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_numbers_are_rejected(tmp_path: Path, capsys, value: str) -> None:
    code, err = _error(tmp_path, capsys, f"XY,{value},2,0,0,0\n")
    assert code == 1 and "line 1, column u" in err and "not a finite number" in err
