"""`clidd-eval pose` and `clidd-eval homography`: protocol pieces with known answers, scenes
rendered with exact geometry by clidd_ros.render, and (when ../shared is there) real pairs."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from clidd_ros.evaluation.homography import real_pairs
from clidd_ros.evaluation.pose import (
    Camera,
    PoseResult,
    leave_one_scene_out,
    load_scenes,
    pose_auc,
    pose_error,
    relative_pose,
)
from clidd_ros.evaluation.runs import gains_against_first, methods_from_args
from clidd_ros.render import render, rotation_about, to_uint8
from clidd_ros.render.scenes import default_camera, room_scene, room_trajectory
from clidd_ros.tools.eval_cli import build_pose_parser
from clidd_ros.tools.eval_cli import main as eval_main


def test_pose_auc_known_curves():
    assert pose_auc(np.zeros(4)) == {"AUC@5": 100.0, "AUC@10": 100.0, "AUC@20": 100.0}
    assert pose_auc(np.full(4, 180.0))["AUC@20"] == 0.0
    # one pair at 2.5 deg: recall rises linearly from (0, 0) to (2.5, 1), then stays at 1
    assert pose_auc(np.array([2.5]))["AUC@5"] == pytest.approx(75.0)
    # half the pairs exact, half failed -> recall 0.5 everywhere
    assert pose_auc(np.array([0.0, 180.0]))["AUC@10"] == pytest.approx(50.0)


def test_relative_pose_maps_camera_a_to_camera_b():
    rng = np.random.default_rng(0)
    cams = [Camera(np.eye(3), rotation_about(rng.normal(size=3), rng.uniform(0, 1)),
                   rng.normal(size=3)) for _ in range(2)]
    world = rng.normal(size=(10, 3))
    in_a = world @ cams[0].R.T + cams[0].t
    in_b = world @ cams[1].R.T + cams[1].t
    rotation, translation = relative_pose(*cams)
    np.testing.assert_allclose(in_a @ rotation.T + translation, in_b, atol=1e-9)
    assert pose_error(rotation, translation, rotation, translation) == pytest.approx((0, 0),
                                                                                     abs=1e-6)
    # a direction estimated with the opposite sign is the same direction (E's ambiguity)
    assert pose_error(rotation, -translation, rotation, translation)[1] == pytest.approx(0)


def _write_rendered_scene(folder, views=(0, 4, 8), wrong_truth: bool = False):
    """A scene folder in the realval layout, rendered from the textured room."""
    camera = default_camera(320, 240)
    poses = room_trajectory(9)
    scene = room_scene()
    (folder / "images").mkdir(parents=True)
    lines = []
    for k in views:
        pose = poses[k]
        image = to_uint8(render(scene, camera, pose)[0])
        cv2.imwrite(str(folder / "images" / f"{k:02d}.png"), cv2.cvtColor(image,
                                                                          cv2.COLOR_RGB2BGR))
        rotation = pose.rotation.T  # world -> camera
        if wrong_truth and k == views[-1]:
            rotation = rotation_about((0, 1, 0), np.radians(30)) @ rotation
        translation = -rotation @ pose.position
        numbers = [*camera.K.ravel(), *rotation.ravel(), *translation]
        lines.append(f"{k:02d}.png " + " ".join(f"{v:.9g}" for v in numbers))
    (folder / "cameras.txt").write_text("# name K R t\n" + "\n".join(lines) + "\n")
    pairs = [f"{a:02d}.png {b:02d}.png" for i, a in enumerate(views) for b in views[i + 1:]]
    (folder / "pairs.txt").write_text("\n".join(pairs) + "\n")


def test_pose_eval_on_rendered_scenes(tmp_path, capsys):
    _write_rendered_scene(tmp_path / "root" / "room")
    _write_rendered_scene(tmp_path / "root" / "room_wrong", wrong_truth=True)
    assert [s.name for s in load_scenes(tmp_path / "root")] == ["room", "room_wrong"]
    out = tmp_path / "out"
    assert eval_main(["pose", "--root", str(tmp_path / "root"), "--baselines", "SIFT",
                      "--max-keypoints", "1024", "--out", str(out), "--plot"]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "6 pose pairs in 2 scenes" in printed
    # a progress bar on stderr while it runs (pairs x methods), the table on stdout
    assert "pose: 100%" in captured.err and "6/6" in captured.err and "SIFT" in captured.err
    assert "pose:" not in printed
    row = json.loads((out / "results.json").read_text())[0]
    assert row["method"] == "SIFT" and row["pairs"] == 6
    exact = [p for p in row["pairs_detail"] if p["scene"] == "room"]
    assert max(p["error_deg"] for p in exact) < 8.0, exact  # measured 1.2 .. 3.5
    # pairs with the 30-degree error in their ground truth must show it
    wrong = [p for p in row["pairs_detail"] if p["scene"] == "room_wrong" and
             p["pair"][1] == "08.png"]
    assert min(p["error_deg"] for p in wrong) > 20.0, wrong
    assert row["scenes"]["room"]["AUC@10"] > row["scenes"]["room_wrong"]["AUC@10"] + 20
    # leaving out the scene with the wrong ground truth leaves the exact one's AUC
    without = row["AUC@10_leave_one_scene_out"]
    assert without["room_wrong"] == pytest.approx(row["scenes"]["room"]["AUC@10"])
    assert without["room"] == pytest.approx(row["scenes"]["room_wrong"]["AUC@10"])
    assert (out / "auc_vs_fps.png").stat().st_size > 1000
    assert (out / "results.csv").read_text().startswith(
        "method,matcher,weights_sha256,keypoints,AUC@5")


def test_pose_eval_names_a_malformed_cameras_file(tmp_path, capsys):
    _write_rendered_scene(tmp_path / "room")
    with open(tmp_path / "room" / "cameras.txt", "a") as handle:
        handle.write("extra.png 1 2 3\n")
    assert eval_main(["pose", "--root", str(tmp_path / "room"), "--baselines", "SIFT"]) == 2
    assert "cameras.txt:5: expected a name and 21 numbers" in capsys.readouterr().err
    assert eval_main(["pose", "--root", str(tmp_path / "nowhere"), "--baselines", "SIFT"]) == 2


def _rendered_image(k: int = 2) -> np.ndarray:
    return to_uint8(render(room_scene(), default_camera(320, 240), room_trajectory(5)[k])[0])


def test_real_homography_layouts(tmp_path, capsys):
    image = _rendered_image()
    homographies = [np.array([[1.0, 0.05, 8], [-0.03, 0.97, 5], [1e-4, 0, 1]]),
                    np.array([[0.9, -0.1, 20], [0.1, 0.9, -4], [0, 1e-4, 1]])]
    simple = tmp_path / "root" / "simple"
    simple.mkdir(parents=True)
    cv2.imwrite(str(simple / "1.png"), image)
    cv2.imwrite(str(simple / "2.png"), cv2.warpPerspective(image, homographies[0], (320, 240)))
    np.savetxt(simple / "H.txt", homographies[0])
    sequence = tmp_path / "root" / "v_room"
    sequence.mkdir()
    cv2.imwrite(str(sequence / "1.ppm"), image)
    for k, homography in enumerate(homographies, 2):
        cv2.imwrite(str(sequence / f"{k}.ppm"), cv2.warpPerspective(image, homography,
                                                                    (320, 240)))
        np.savetxt(sequence / f"H_1_{k}", homography)
    pairs = real_pairs(tmp_path / "root")
    assert [p.name for p in pairs] == ["simple", "v_room/1-2", "v_room/1-3"]
    out = tmp_path / "out"
    assert eval_main(["homography", "--root", str(tmp_path / "root"), "--baselines", "SIFT",
                      "--out", str(out)]) == 0
    row = json.loads((out / "results.json").read_text())[0]
    assert row["pairs"] == 3 and row["MHA@3"] == 100.0, row
    assert set(row["corner_errors"]) == {"simple", "v_room/1-2", "v_room/1-3"}
    (simple / "H.txt").write_text("1 0 0\n0 1 0\n")
    assert eval_main(["homography", "--root", str(tmp_path / "root"), "--baselines",
                      "SIFT"]) == 2
    assert "H.txt: expected a finite 3x3 matrix" in capsys.readouterr().err


def test_shipped_a48_on_a_real_scene(shared_dir, tmp_path):
    """Strecha entry-P10 (17 pairs): the shipped A48 measured 84.1 AUC@10, SIFT 79.9."""
    scene = shared_dir / "data/realval/pose/strecha_entry_p10"
    if not scene.is_dir():
        pytest.skip("../shared/data/realval is absent")
    out = tmp_path / "out"
    assert eval_main(["pose", "--root", str(scene), "--variant", "A48", "--out", str(out)]) == 0
    row = json.loads((out / "results.json").read_text())[0]
    assert row["pairs"] == 17
    assert row["AUC@10"] > 78.0, row["AUC@10"]


def test_max_image_size_runs_the_network_smaller_with_keypoints_in_image_pixels(tmp_path):
    """--max-image-size caps the network input; keypoints come back in the image's pixels, so
    the poses stay right (an unscaled keypoint set would give errors of tens of degrees)."""
    _write_rendered_scene(tmp_path / "root" / "room")
    rows = {}
    for cap in (None, 160):
        out = tmp_path / f"out{cap}"
        cap_args = ["--max-image-size", str(cap)] if cap else []
        assert eval_main(["pose", "--root", str(tmp_path / "root"), "--variant", "A48",
                          "--max-keypoints", "512", *cap_args, "--out", str(out)]) == 0
        rows[cap] = json.loads((out / "results.json").read_text())[0]
    assert rows[None]["method"] == "CLIDD-A48" and rows[160]["method"] == "CLIDD-A48 max 160 px"
    # measured AUC@10: 83.7 at 320x240, 58.6 with the network at 160x96 (fewer, coarser points)
    assert rows[None]["AUC@10"] > 70.0 and 40.0 < rows[160]["AUC@10"] < rows[None]["AUC@10"]


@pytest.mark.parametrize(("flags", "expected"), [
    ([], [("CLIDD-A48", "subpixel")]),
    (["--keypoints", "integer"], [("CLIDD-A48 integer", "integer")]),
    (["--keypoints", "both"], [("CLIDD-A48", "subpixel"), ("CLIDD-A48 integer", "integer")]),
    (["--subpixel"], [("CLIDD-A48", "subpixel"), ("CLIDD-A48 integer", "integer")]),
    (["--baselines", "SIFT"], [("CLIDD-A48", "subpixel"), ("SIFT", None)]),
])
def test_keypoint_modes_name_their_rows(flags, expected):
    """Sub-pixel keypoints are the default (the extractor's); integer rows say so in their name
    and in their keypoints field, which clidd-train ship and record read."""
    args = build_pose_parser().parse_args(["--root", ".", "--variant", "A48", *flags])
    methods = methods_from_args(args)
    assert [(m.name, m.keypoints) for m in methods] == expected


def _row(method: str, errors: dict[str, list[float]]) -> dict:
    """A pose result row as clidd-eval writes it, from per-scene pair errors."""
    results = [PoseResult(scene, (f"{k}a", f"{k}b"), error, 100, 50)
               for scene, scene_errors in errors.items()
               for k, error in enumerate(scene_errors)]
    return {"method": method, "matcher": "mnn", "keypoints": "subpixel",
            "AUC@10": pose_auc(np.array([r.error_deg for r in results]))["AUC@10"],
            "pairs_detail": [{"scene": r.scene, "pair": list(r.pair), "error_deg": r.error_deg,
                              "matches": r.matches, "inliers": r.inliers} for r in results]}


def test_leave_one_scene_out_shows_a_gain_that_one_scene_makes_alone():
    """B gains overall only because 4 pairs of scene 'small' go from failures to 1 degree;
    on the other two scenes it is worse: the shipping rule must see that."""
    base = _row("CLIDD-G128 (old.pt)", {"a": [2.0] * 10, "b": [3.0] * 10, "small": [180.0] * 4})
    new = _row("CLIDD-G128 (new.pt)", {"a": [2.5] * 10, "b": [3.5] * 10, "small": [1.0] * 4})
    assert new["AUC@10"] > base["AUC@10"] + 10
    without = leave_one_scene_out([PoseResult(p["scene"], tuple(p["pair"]), p["error_deg"], 0, 0)
                                   for p in new["pairs_detail"]])
    assert without["small"] == pytest.approx(pose_auc(np.array([2.5] * 10 + [3.5] * 10))[
        "AUC@10"])
    other = _row("CLIDD-M64", {"a": [1.0] * 10, "b": [1.0] * 10, "small": [1.0] * 4})
    [line] = gains_against_first([base, other, new])  # M64 has no earlier row of its own
    assert line.startswith("CLIDD-G128 (new.pt) against CLIDD-G128 (old.pt): AUC@10 +")
    assert line.endswith("-4.9 at worst (without small)")  # 70.9 against 75.8 by hand
