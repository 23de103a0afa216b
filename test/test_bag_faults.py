"""`clidd-bag process` on the storage formats rosbag2 writes, and on broken input (issue 10):
every fault exits 2 with a message naming it, no traceback, no output bag left behind;
SIGINT during processing leaves a closed, valid bag of what was processed."""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from bag_helpers import BAGS, REPO, TYPESTORE, read_topic, topic_counts
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from clidd_ros.bagtools import fixtures
from clidd_ros.tools.bag_cli import main

PLANAR = BAGS / "planar_flight"
FAST = ["--weights", "random", "--device", "cpu", "--max-keypoints", "128",
        "--max-image-size", "96", "--no-progress"]
FRAMES = 3


def source_messages(count=FRAMES):
    """The first ``count`` mono images and poses of planar_flight, raw, with connections."""
    with AnyReader([PLANAR], default_typestore=TYPESTORE) as reader:
        conns = [c for c in reader.connections
                 if c.topic in (fixtures.MONO_TOPIC, fixtures.POSE_TOPIC)]
        messages = [(c, t, bytes(raw)) for c, t, raw in reader.messages(conns)]
    return conns, messages[: 2 * count]


def write_rosbags(path: Path, plugin: StoragePlugin, compress: bool, version: int = 9) -> Path:
    conns, messages = source_messages()
    writer = Writer(path, version=version, storage_plugin=plugin)
    if compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        out = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=TYPESTORE)
               for c in conns}
        for conn, t, raw in messages:
            writer.write(out[conn.id], t, raw)
    return path


def write_lz4_mcap(path: Path) -> Path:
    """MCAP with lz4 chunks written by the mcap library, plus rosbag2 metadata.yaml."""
    conns, messages = source_messages()
    path.mkdir()
    with open(path / "data.mcap", "wb") as stream:
        writer = McapWriter(stream, compression=CompressionType.LZ4)
        writer.start(profile="ros2", library="test")
        channels = {}
        for conn in conns:
            schema = writer.register_schema(
                conn.msgtype, "ros2msg",
                TYPESTORE.generate_msgdef(conn.msgtype, ros_version=2)[0].encode())
            channels[conn.id] = writer.register_channel(conn.topic, "cdr", schema)
        for conn, t, raw in messages:
            writer.add_message(channels[conn.id], log_time=t, data=raw, publish_time=t)
        writer.finish()
    write_metadata(path, "mcap", ["data.mcap"], conns, messages, version=9)
    return path


def write_metadata(path, storage, files, conns, messages, version):
    counts = {c.topic: sum(1 for x, _, _ in messages if x.id == c.id) for c in conns}
    start = messages[0][1]
    info = {
        "version": version, "storage_identifier": storage, "relative_file_paths": files,
        "duration": {"nanoseconds": messages[-1][1] - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": len(messages),
        "topics_with_message_count": [
            {"topic_metadata": {"name": c.topic, "type": c.msgtype,
                                "serialization_format": "cdr", "offered_qos_profiles": ""},
             "message_count": counts[c.topic]} for c in conns],
        "compression_format": "", "compression_mode": "",
    }
    (path / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}))


def as_old_metadata(bag: Path, version: int) -> Path:
    """Rewrite a bag's metadata.yaml the way rosbag2 of that version wrote it (fewer keys)."""
    data = yaml.safe_load((bag / "metadata.yaml").read_text())
    info = data["rosbag2_bagfile_information"]
    info["version"] = version
    for key in ("custom_data", "ros_distro"):
        info.pop(key, None)
    for topic in info["topics_with_message_count"]:
        topic["topic_metadata"].pop("type_description_hash", None)
        topic["topic_metadata"]["offered_qos_profiles"] = ""
    if version < 5:
        info.pop("files", None)
    (bag / "metadata.yaml").write_text(yaml.safe_dump(data))
    return bag


INPUTS = {
    "mcap_plain": lambda p: write_rosbags(p, StoragePlugin.MCAP, compress=False),
    "mcap_zstd": lambda p: write_rosbags(p, StoragePlugin.MCAP, compress=True),
    "mcap_lz4": write_lz4_mcap,
    "sqlite3_v8": lambda p: write_rosbags(p, StoragePlugin.SQLITE3, False, version=8),
    "sqlite3_v5": lambda p: as_old_metadata(write_rosbags(p, StoragePlugin.SQLITE3, False, 8), 5),
    "mcap_v6": lambda p: as_old_metadata(write_rosbags(p, StoragePlugin.MCAP, True), 6),
    "mcap_v7": lambda p: as_old_metadata(write_rosbags(p, StoragePlugin.MCAP, True), 7),
    "mcap_file_only": lambda p: next(write_rosbags(p, StoragePlugin.MCAP, True).glob("*.mcap")),
}


@pytest.mark.parametrize("kind", sorted(INPUTS))
def test_process_reads_every_rosbag2_storage_and_metadata_version(tmp_path, kind, capsys):
    source = INPUTS[kind](tmp_path / "in")
    if kind.startswith("sqlite3"):
        assert any(source.glob("*.db3"))
    output = tmp_path / "out"
    assert main(["process", str(source), str(output), *FAST]) == 0, capsys.readouterr().err
    features = read_topic(output, f"{fixtures.MONO_TOPIC}/features")
    assert len(features) == FRAMES
    assert topic_counts(output)[fixtures.POSE_TOPIC] == FRAMES


def run_cli(args, capsys) -> tuple[int, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def assert_clean_failure(code, text, output: Path, *needles):
    assert code == 2, text
    assert "Traceback" not in text
    for needle in needles:
        assert re.search(needle, text, re.IGNORECASE), (needle, text)
    assert not output.exists()
    leftovers = [p.name for p in output.parent.iterdir() if ".partial-" in p.name]
    assert not leftovers, leftovers


def copy_bag(tmp_path: Path) -> Path:
    bag = tmp_path / "bag"
    shutil.copytree(PLANAR, bag)
    (bag / "planar_flight.mcap").rename(bag / "bag.mcap")
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("planar_flight.mcap", "bag.mcap"))
    return bag


def truncate(bag: Path) -> None:
    data = bag / "bag.mcap"
    with open(data, "r+b") as stream:
        stream.truncate(data.stat().st_size // 2)


def corrupt_a_chunk(bag: Path) -> None:
    data = bag / "bag.mcap"
    with open(data, "r+b") as stream:
        stream.seek(int(data.stat().st_size * 0.6))
        stream.write(bytes(range(256)) * 4)


def edit_metadata(change):
    def apply(bag: Path) -> None:
        meta = bag / "metadata.yaml"
        meta.write_text(change(meta.read_text()))
    return apply


FAULTS = {
    "truncated": (truncate, ["truncated|corrupt|cannot open", "bag"]),
    "corrupt_chunk": (corrupt_a_chunk, ["truncated or corrupt"]),
    "metadata_not_yaml": (edit_metadata(lambda t: "{{{: not yaml"), ["YAML"]),
    "metadata_missing_key": (edit_metadata(lambda t: t.replace("storage_identifier", "x")),
                             ["storage_identifier"]),
    "metadata_future_version": (edit_metadata(lambda t: t.replace("version: 9",
                                                                  "version: 42")),
                                ["version 42"]),
    "metadata_wrong_file": (edit_metadata(lambda t: t.replace("bag.mcap", "gone.mcap")),
                            ["missing", "gone.mcap"]),
    "metadata_deleted": (lambda bag: (bag / "metadata.yaml").unlink(), ["metadata.yaml"]),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_broken_bags_exit_2_with_a_clear_message(tmp_path, capsys, fault):
    damage, needles = FAULTS[fault]
    bag = copy_bag(tmp_path)
    damage(bag)
    output = tmp_path / "out"
    code, text = run_cli(["process", bag, output, *FAST], capsys)
    assert_clean_failure(code, text, output, str(bag.name), *needles)
    code, text = run_cli(["info", bag], capsys)
    if fault != "corrupt_chunk":  # info reads only the first images, ahead of the damage
        assert code == 2 and "Traceback" not in text


def test_a_bag_with_zero_messages(tmp_path, capsys):
    bag = tmp_path / "empty"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection("/camera/image", "sensor_msgs/msg/Image", typestore=TYPESTORE)
    output = tmp_path / "out"
    code, text = run_cli(["process", bag, output, *FAST], capsys)
    assert_clean_failure(code, text, output, "no messages")


def test_unknown_message_types_without_definitions(tmp_path, capsys):
    bag = tmp_path / "unknown"
    with Writer(bag, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection("/widget", "acme_msgs/msg/Widget", msgdef="",
                                     rihs01="RIHS01_" + "0" * 64)
        writer.write(conn, 1, b"\x00\x01\x00\x00\x07\x00\x00\x00")
    output = tmp_path / "out"
    code, text = run_cli(["process", bag, output, *FAST], capsys)
    assert_clean_failure(code, text, output, "acme_msgs/msg/Widget")


@pytest.mark.parametrize("args,needle", [
    (["--topic", "/nope"], "no topic '/nope'"),
    (["--topic", fixtures.POSE_TOPIC], "PoseStamped, not sensor_msgs/msg/Image"),
    (["--variant", "Z99"], "variant 'Z99' is unknown"),
    (["--weights", "/does/not/exist.pt"], "exist.pt"),
    (["--method", "magic"], "method 'magic'"),
])
def test_bad_topics_and_settings(tmp_path, capsys, args, needle):
    output = tmp_path / "out"
    code, text = run_cli(["process", PLANAR, output, *FAST, *args], capsys)
    assert_clean_failure(code, text, output, re.escape(needle))


def test_missing_bag_and_non_image_bag(tmp_path, capsys):
    output = tmp_path / "out"
    code, text = run_cli(["process", tmp_path / "nowhere", output, *FAST], capsys)
    assert_clean_failure(code, text, output, "no such bag")
    poses_only = tmp_path / "poses"
    with Writer(poses_only, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/pose", "geometry_msgs/msg/PoseStamped",
                                     typestore=TYPESTORE)
        _, messages = source_messages(1)
        writer.write(conn, 5, next(raw for c, _, raw in messages
                                   if c.topic == fixtures.POSE_TOPIC))
    code, text = run_cli(["process", poses_only, output, *FAST], capsys)
    assert_clean_failure(code, text, output, "no sensor_msgs/Image")


def test_existing_output_is_kept_unless_overwrite(tmp_path, capsys):
    output = tmp_path / "out"
    output.mkdir()
    (output / "keep").write_text("mine")
    code, text = run_cli(["process", PLANAR, output, *FAST], capsys)
    assert code == 2 and "exists already" in text and (output / "keep").exists()
    code, text = run_cli(["process", INPUTS["mcap_zstd"](tmp_path / "small"), output, *FAST,
                          "--overwrite"], capsys)
    assert code == 0 and not (output / "keep").exists()
    assert len(read_topic(output, f"{fixtures.MONO_TOPIC}/features")) == FRAMES


def test_missing_output_folders_are_created(tmp_path, capsys):
    """As `ros2 bag record -o a/b/c` does; only an existing output needs --overwrite."""
    output = tmp_path / "new" / "folders" / "out"
    code, text = run_cli(["process", INPUTS["mcap_zstd"](tmp_path / "small"), output, *FAST],
                         capsys)
    assert code == 0, text
    assert len(read_topic(output, f"{fixtures.MONO_TOPIC}/features")) == FRAMES
    assert [p.name for p in output.parent.iterdir()] == ["out"]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_process_keeps_a_valid_bag_of_what_was_done(tmp_path, signum):
    output = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "clidd_ros.tools.bag_cli", "process", str(PLANAR), str(output),
         "--weights", "random", "--device", "cpu", "--max-keypoints", "128"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    progress = ""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # tqdm redraws with \r: read characters
        char = proc.stderr.read(1)
        if not char:
            break
        progress += char
        if re.search(r" ([3-9]|\d\d)/60 ", progress):
            break
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err
    assert "interrupted" in out and "Traceback" not in err
    features = read_topic(output, f"{fixtures.MONO_TOPIC}/features")
    done = sum(len(read_topic(output, f"{t}/features"))
               for t in (fixtures.MONO_TOPIC, fixtures.COLOR_TOPIC, fixtures.COMPRESSED_TOPIC))
    assert 3 <= done < 60 and len(features) >= 1
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
