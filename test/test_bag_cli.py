"""`clidd-bag` record / info / generate and --help; bag I/O helpers."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from bag_helpers import BAGS, REPO, read_topic, stamp_ns, topic_counts

from clidd_ros.bagio import BagError, BagWriter
from clidd_ros.bagio import messages as m
from clidd_ros.model.weights import load_manifest
from clidd_ros.render import procedural_texture
from clidd_ros.tools.bag_cli import main
from clidd_ros.tools.bag_record import camera_info_topic
from msg_adapters import compressed_to_numpy, image_to_numpy, pointcloud2_to_features

SUBCOMMANDS = ("record", "process", "play", "info", "recover", "generate")


def test_console_script_help():
    script = REPO / ".venv" / "bin" / "clidd-bag"
    if not script.exists():
        pytest.skip("clidd-bag is not installed in .venv (pip install -e .)")
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0
    for name in SUBCOMMANDS:
        assert name in result.stdout


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    assert f"clidd-bag {name}" in capsys.readouterr().out


def make_images(folder: Path, count=4, gray=False, size=(96, 72), names=None):
    folder.mkdir()
    frames = []
    for k in range(count):
        rgb = procedural_texture(size[1], size[0], seed=k)
        image = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if gray else cv2.cvtColor(
            rgb, cv2.COLOR_RGB2BGR)
        name = names[k] if names else f"{k:06d}"
        cv2.imwrite(str(folder / f"{name}.png"), image)
        frames.append(image)
    return frames


def write_intrinsics(path: Path, size=(96, 72), rate=5.0):
    path.write_text(yaml.safe_dump({"width": size[0], "height": size[1], "fx": 80.0,
                                    "fy": 81.0, "cx": 47.5, "cy": 35.5,
                                    "distortion": [0.1, -0.2, 0.0, 0.0, 0.05],
                                    "rate_hz": rate}))
    return path


def test_record_a_folder_with_camera_info(tmp_path, capsys):
    frames = make_images(tmp_path / "images")
    intrinsics = write_intrinsics(tmp_path / "intrinsics.yaml")
    out = tmp_path / "bag"
    assert main(["record", str(out), "--images", str(tmp_path / "images"), "--camera-info",
                 str(intrinsics), "--start-time", "100", "--frame-id", "cam"]) == 0
    images = read_topic(out, "/camera/image_raw")
    infos = read_topic(out, "/camera/camera_info")
    assert len(images) == len(infos) == 4
    for k, ((t, img), (_, info)) in enumerate(zip(images, infos)):
        assert t == stamp_ns(img.header) == 100_000_000_000 + k * 200_000_000  # 5 Hz
        assert img.encoding == "rgb8" and img.header.frame_id == "cam"
        np.testing.assert_array_equal(image_to_numpy(img),
                                      cv2.cvtColor(frames[k], cv2.COLOR_BGR2RGB))
        assert list(info.d) == pytest.approx([0.1, -0.2, 0.0, 0.0, 0.05])
        assert info.k[0] == 80.0 and info.k[4] == 81.0 and stamp_ns(info.header) == t
    assert "wrote" in capsys.readouterr().out


def test_record_gray_compressed_with_filename_stamps(tmp_path):
    names = ["1311868169.163498", "1311868169.263274", "1311868169.363470"]
    frames = make_images(tmp_path / "images", 3, gray=True, names=names)
    out = tmp_path / "bag"
    assert main(["record", str(out), "--images", str(tmp_path / "images"), "--compressed",
                 "png", "--stamps", "filenames"]) == 0
    messages = read_topic(out, "/camera/image_raw/compressed")
    assert [stamp_ns(msg.header) for _, msg in messages] == [
        round(float(n) * 1e9) for n in names]
    for (_, msg), frame in zip(messages, frames):
        assert msg.format == "mono8; png compressed mono8"
        np.testing.assert_array_equal(compressed_to_numpy(msg), frame)  # png is lossless


def test_record_a_video_and_mono16(tmp_path):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 8.0, (96, 72))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for k in range(5):
        writer.write(cv2.cvtColor(procedural_texture(72, 96, seed=k), cv2.COLOR_RGB2BGR))
    writer.release()
    out = tmp_path / "bag"
    assert main(["record", str(out), "--images", str(video), "--encoding", "mono16",
                 "--start-time", "0"]) == 0
    images = read_topic(out, "/camera/image_raw")
    assert len(images) == 5
    assert images[1][0] - images[0][0] == 125_000_000  # the video's 8 FPS
    assert images[0][1].encoding == "mono16" and image_to_numpy(images[0][1]).dtype == np.uint16


@pytest.mark.parametrize("case,needle", [
    ("missing", "no such folder"),
    ("empty", "no images"),
    ("bad_yaml", "lacks the key 'fy'"),
    ("size_mismatch", "camera YAML says 640x480"),
    ("bad_stamps", "not a time in seconds"),
])
def test_record_errors(tmp_path, capsys, case, needle):
    images = tmp_path / "images"
    args = ["record", str(tmp_path / "bag"), "--images", str(images)]
    if case == "empty":
        images.mkdir()
    elif case != "missing":
        make_images(images, 2, names=["left", "right"] if case == "bad_stamps" else None)
    if case == "bad_yaml":
        (tmp_path / "c.yaml").write_text("width: 96\nheight: 72\nfx: 1\ncx: 1\ncy: 1\n")
        args += ["--camera-info", str(tmp_path / "c.yaml")]
    if case == "size_mismatch":
        args += ["--camera-info", str(write_intrinsics(tmp_path / "c.yaml", (640, 480)))]
    if case == "bad_stamps":
        args += ["--stamps", "filenames"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "bag").exists()
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]


def test_ros_camera_calibration_yaml(tmp_path):
    path = tmp_path / "calib.yaml"
    path.write_text(yaml.safe_dump({
        "image_width": 640, "image_height": 480,
        "camera_matrix": {"rows": 3, "cols": 3,
                          "data": [500.0, 0, 320.0, 0, 501.0, 240.0, 0, 0, 1]},
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.1, 0, 0, 0, 0]}}))
    intrinsics = m.load_intrinsics(path)
    assert (intrinsics.width, intrinsics.fx, intrinsics.fy, intrinsics.cy) == (640, 500, 501, 240)
    assert intrinsics.distortion[0] == 0.1


def test_info_reports_topics_counts_and_image_formats(capsys):
    assert main(["info", str(BAGS / "planar_flight"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    topics = {t["name"]: t for t in info["topics"]}
    assert info["messages"] == 120 and info["duration_s"] == pytest.approx(1.9)
    assert topics["/camera/image_mono"]["image"] == {"width": 320, "height": 240,
                                                     "encoding": "mono8"}
    assert topics["/camera/image_color/compressed"]["image"]["format"].endswith("bgr8")
    assert topics["/camera/pose"]["rate_hz"] == pytest.approx(10.0)
    assert main(["info", str(BAGS / "textured_room")]) == 0
    table = capsys.readouterr().out
    assert "/camera/image_mono" in table and "320x240 mono8" in table and "2.900 s" in table


def test_info_of_a_bag_without_images(tmp_path, capsys):
    """A recording of features only (the README's camera quick start) has no image topic."""
    with BagWriter(tmp_path / "bag") as bag:
        conn = bag.add_topic("/a", "std_msgs/msg/String")
        bag.write_message(conn, 5, m.TYPES["std_msgs/msg/String"](data="no image"))
    assert main(["info", str(tmp_path / "bag")]) == 0
    assert "/a" in capsys.readouterr().out


def test_generate_a_small_fixture(tmp_path):
    out = tmp_path / "mini"
    assert main(["generate", "planar_flight", str(out), "--frames", "3", "--width", "64",
                 "--height", "48", "--rate", "4"]) == 0
    counts = topic_counts(out)
    assert set(counts.values()) == {3} and len(counts) == 6
    homographies = read_topic(out, "/ground_truth/homography_to_first")
    np.testing.assert_allclose(m.matrix_from_message(homographies[0][1]), np.eye(3),
                               atol=1e-12)
    assert main(["generate", "planar_flight", str(out), "--frames", "2"]) == 2  # exists


def test_camera_info_topic_sits_beside_the_image_topic():
    assert camera_info_topic("/camera/image_raw") == "/camera/camera_info"
    assert camera_info_topic("/cam/left/image_raw/compressed") == "/cam/left/camera_info"


def test_matrix_message_round_trip_with_offset_and_stride():
    matrix = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(m.matrix_from_message(m.matrix_message(matrix)), matrix)
    msg = m.matrix_message(matrix)
    msg.layout.data_offset = 2
    msg.data = np.concatenate([[9.0, 9.0], msg.data])
    np.testing.assert_array_equal(m.matrix_from_message(msg), matrix)


def test_writer_abort_and_keyboard_interrupt(tmp_path):
    target = tmp_path / "bag"
    with pytest.raises(RuntimeError), BagWriter(target) as bag:
        bag.add_topic("/a", "std_msgs/msg/String")
        raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(KeyboardInterrupt), BagWriter(target) as bag:
        conn = bag.add_topic("/a", "std_msgs/msg/String")
        bag.write_message(conn, 5, m.TYPES["std_msgs/msg/String"](data="kept"))
        raise KeyboardInterrupt
    assert read_topic(target, "/a")[0][1].data == "kept"
    with pytest.raises(BagError, match="exists already"):
        BagWriter(target)
    (tmp_path / "file").write_text("in the way")
    with pytest.raises(BagError, match="cannot create its folder"):
        BagWriter(tmp_path / "file" / "bag")
    shutil.rmtree(target)


def test_process_takes_a_ros_params_file_and_flags_override_it(tmp_path, capsys):
    source = tmp_path / "small"
    make_images(tmp_path / "images", 2)
    assert main(["record", str(source), "--images", str(tmp_path / "images")]) == 0
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "weights": "random", "device": "cpu", "max_keypoints": 64, "method": "mnn",
        "threshold": 0.0, "descriptor_encoding": "int8"}}}))
    out = tmp_path / "out"
    assert main(["process", str(source), str(out), "--params-file", str(params),
                 "--max-keypoints", "32", "--no-progress"]) == 0
    features = [pointcloud2_to_features(msg) for _, msg in
                read_topic(out, "/camera/image_raw/features")]
    assert len(features) == 2
    assert all(f.descriptor_encoding == "int8" and len(f.keypoints) <= 32 for f in features)
    # The node config as shipped asks for the shipped weights: a clear error while they are
    # missing, or a normal run once they are there.
    code = main(["process", str(source), str(tmp_path / "shipped"), "--params-file",
                 str(REPO / "config" / "extractor.yaml"), "--device", "cpu", "--no-progress"])
    err = capsys.readouterr().err
    if "A48" in load_manifest().get("variants", {}):
        assert code == 0
    else:
        assert code == 2 and "weights" in err and "Traceback" not in err
        assert not (tmp_path / "shipped").exists()


@pytest.mark.parametrize("args,needle", [
    (["play", "/no/such/bag"], "no such bag"),
    (["play", str(BAGS / "planar_flight"), "--topics", "/nope"], "no topic '/nope'"),
    (["play", str(BAGS / "planar_flight"), "--rate", "0"], "--rate must be positive"),
    (["play", str(BAGS / "planar_flight"), "--remap", "/a=/b"], "expected FROM:=TO"),
    (["info", "/no/such/bag"], "no such bag"),
])
def test_play_and_info_errors(capsys, args, needle):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_live_record_without_publishers_times_out_cleanly(tmp_path, capsys, ros_domain_id):
    out = tmp_path / "bag"
    assert main(["record", str(out), "--topics", "/nobody_publishes_this",
                 "--discovery-timeout", "1"]) == 2
    err = capsys.readouterr().err
    assert "no publisher appeared on /nobody_publishes_this" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
