"""`clidd-bag recover` (issue 19): a writer killed with SIGKILL leaves a partial folder whose
MCAP has no summary, footer or metadata.yaml; recovery makes a bag of every message handed to
the disk, drops a torn last record and counts it, and refuses what it cannot recover without
leaving anything behind. The end-to-end case: `clidd-bag record --topics` over a live
`clidd-bag play`, killed with SIGKILL."""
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
from bag_helpers import BAGS, REPO, TYPESTORE, topic_counts
from rosbags.highlevel import AnyReader

from clidd_ros.bagio import BagError, BagReader, BagWriter, recover
from clidd_ros.bagio import messages as m
from clidd_ros.bagtools import fixtures
from clidd_ros.tools.bag_cli import main

PLANAR = BAGS / "planar_flight"
TOPICS = (fixtures.MONO_TOPIC, fixtures.POSE_TOPIC)
BAG_CLI = [sys.executable, "-m", "clidd_ros.tools.bag_cli"]
# Copies planar_flight's first messages into a BagWriter that saves a chunk after every one
# of them, says where its partial folder is, and waits to be killed.
KILLED_WRITER = """
import sys, time
from pathlib import Path
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from clidd_ros.bagio import BagWriter
source, output, count, topics = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
bag = BagWriter(output, chunk_seconds=0.0)
with AnyReader([Path(source)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
    conns = [c for c in reader.connections if c.topic in topics]
    out = {c.id: bag.add_topic(c.topic, c.msgtype) for c in conns}
    for k, (conn, stamp, raw) in enumerate(reader.messages(conns)):
        if k == count:
            break
        bag.write(out[conn.id], stamp, raw)
print(bag.partial, flush=True)
time.sleep(600)
"""


def cli_env() -> dict[str, str]:
    """This test's environment (its ROS_DOMAIN_ID too) for the processes it starts."""
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")


def source_messages(count: int) -> list[tuple[str, int, bytes]]:
    with AnyReader([PLANAR], default_typestore=TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic in TOPICS]
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(conns)][:count]


def bag_messages(bag: Path) -> list[tuple[str, int, bytes]]:
    with BagReader(bag) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def killed_writer(tmp_path: Path, count: int) -> Path:
    """The partial folder of a real writer process killed by SIGKILL after ``count``
    messages; its bag ``tmp_path / "out"`` was never made."""
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(PLANAR),
                             str(tmp_path / "out"), str(count), *TOPICS],
                            stdout=subprocess.PIPE, text=True, env=cli_env(), cwd=REPO)
    try:
        partial = Path(proc.stdout.readline().strip())
    finally:
        proc.kill()
        proc.wait(timeout=60)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert partial.name.startswith(".out.partial-") and not (tmp_path / "out").exists()
    return partial


def test_recover_the_partial_folder_of_a_killed_writer(tmp_path, capsys):
    partial = killed_writer(tmp_path, 12)
    assert not (partial / "out" / "metadata.yaml").exists()
    # the bag folder inside the partial one: recovering it in place would leave the bag in
    # the hidden folder the next run deletes; the hint names the partial folder instead
    assert main(["info", str(partial / "out")]) == 2
    hint = f"`clidd-bag recover {partial}` writes the bag {tmp_path / 'out'} from its MCAP"
    assert hint in capsys.readouterr().err
    assert main(["recover", str(partial)]) == 0
    out = capsys.readouterr().out
    target = tmp_path / "out"
    assert f"recovered {target}: 12 messages" in out, out
    assert "no record is cut off" in out and f"removed the partial folder {partial}" in out
    assert bag_messages(target) == source_messages(12)
    assert not partial.exists()
    with BagReader(target) as reader:  # the metadata counts what the MCAP holds
        assert reader.message_count == 12
        assert {t.name: t.msgtype for t in reader.topics().values()} == {
            fixtures.MONO_TOPIC: "sensor_msgs/msg/Image",
            fixtures.POSE_TOPIC: "geometry_msgs/msg/PoseStamped"}


def test_info_of_a_folder_without_metadata_suggests_only_a_recover_that_works(tmp_path,
                                                                            capsys):
    def info_error(folder: Path) -> str:
        assert main(["info", str(folder)]) == 2
        return capsys.readouterr().err

    (tmp_path / "empty").mkdir()
    assert "clidd-bag recover" not in info_error(tmp_path / "empty")  # it would refuse it
    mcap = tmp_path / "lost" / "planar_flight.mcap"
    mcap.parent.mkdir()
    shutil.copy(PLANAR / "planar_flight.mcap", mcap)
    assert f"`clidd-bag recover {mcap.parent}` writes the bag {mcap.parent} " in \
        info_error(mcap.parent)
    (mcap.parent / "notes.txt").write_text("x")  # in place only where the MCAP is alone
    assert f"`clidd-bag recover {mcap.parent} --output NEW_BAG`" in info_error(mcap.parent)
    assert main(["recover", str(mcap.parent), "--output", str(tmp_path / "new")]) == 0
    shutil.copy(mcap, mcap.with_name("second.mcap"))
    assert "clidd-bag recover" not in info_error(mcap.parent)


def test_a_torn_last_record_is_dropped_and_counted(tmp_path):
    partial = killed_writer(tmp_path, 12)
    mcap = partial / "out" / "out.mcap"
    size = mcap.stat().st_size
    os.truncate(mcap, size * 2 // 3)  # a cut inside a chunk, as a kill during a write makes
    result = recover(partial, keep_partial=True)
    kept = bag_messages(tmp_path / "out")
    assert 0 < len(kept) < 12 and kept == source_messages(len(kept))
    assert result.counts == {t: sum(1 for m in kept if m[0] == t) for t in TOPICS}
    assert 0 < result.kept_bytes < size * 2 // 3 == result.source_bytes
    assert result.stopped_by == "the file ends inside a record"
    torn = size * 2 // 3 - result.kept_bytes
    assert f"dropped a torn last record of {torn} bytes" in "\n".join(result.lines())
    assert partial.exists()  # --keep-partial


def test_writer_saves_a_quiet_topic_within_chunk_seconds(tmp_path):
    """The time bound: a message that is not followed by others is on disk once it is
    ``chunk_seconds`` old and the writer is told so (the recorder does, every 50 ms)."""
    def on_disk() -> int:
        peek = tmp_path / "peek"
        try:
            return sum(recover(bag.partial, peek, keep_partial=True).counts.values())
        except BagError as exc:
            assert "no message could be recovered" in str(exc)
            return 0
        finally:
            shutil.rmtree(peek, ignore_errors=True)

    pose = TYPESTORE.serialize_cdr(m.pose_stamped((0, 0, 0, 1), (1, 2, 3), m.header(1, "a")),
                                   "geometry_msgs/msg/PoseStamped")
    with BagWriter(tmp_path / "out", chunk_seconds=2.0) as bag:
        conn = bag.add_topic("/pose", "geometry_msgs/msg/PoseStamped")
        written = time.monotonic()
        bag.write(conn, 1, pose)
        bag.save_due()
        if time.monotonic() - written < 1.5:  # else this machine stalled past the bound
            assert on_disk() == 0  # rosbags alone keeps it in memory until 1 MiB
        time.sleep(max(0.0, written + 2.05 - time.monotonic()))
        bag.save_due()
        assert on_disk() == 1
    assert bag_messages(tmp_path / "out") == [("/pose", 1, bytes(pose))]


def test_recover_a_bag_whose_metadata_is_lost_in_place(tmp_path, capsys):
    bag = tmp_path / "planar_flight"
    shutil.copytree(PLANAR, bag)
    (bag / "metadata.yaml").unlink()
    assert main(["recover", str(bag)]) == 0
    out = capsys.readouterr().out
    assert f"recovered {bag}: " in out and "to the end of its data" in out, out
    assert topic_counts(bag) == topic_counts(PLANAR)
    with BagReader(bag) as reader, BagReader(PLANAR) as original:
        assert reader.topics() == original.topics()
        assert [c.digest for c in reader.connections] == [
            original.definition(c)[1] for c in original.connections]


def test_recover_an_mcap_of_another_writer_to_a_named_output(tmp_path, capsys):
    """lz4 chunks and schemas outside them (the mcap library's layout); a bare .mcap file
    needs --output."""
    from test_bag_faults import INPUTS

    source = INPUTS["mcap_lz4"](tmp_path / "lz4") / "data.mcap"
    assert main(["recover", str(source)]) == 2
    assert "name the recovered bag with --output" in capsys.readouterr().err
    assert main(["recover", str(source), "--output", str(tmp_path / "a" / "b")]) == 0
    assert topic_counts(tmp_path / "a" / "b") == topic_counts(tmp_path / "lz4")
    assert source.exists()


def test_recover_refuses_what_it_cannot_recover(tmp_path, capsys):
    def refused(args, needle):
        before = sorted(p.name for p in tmp_path.iterdir())
        assert main(["recover", *map(str, args)]) == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, err
        assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing left behind

    refused([tmp_path / "nowhere"], "no such file or folder")
    refused([PLANAR], "complete bag; nothing to recover")
    (tmp_path / "empty").mkdir()
    refused([tmp_path / "empty"], "expected one .mcap file")
    (tmp_path / "notes.txt").write_text("x")
    refused([tmp_path / "notes.txt"], "not an MCAP file")
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "garbage.mcap").write_bytes(b"\x00" * 100)
    refused([tmp_path / "garbage"], "not a readable MCAP file")
    (tmp_path / "header_only").mkdir()
    with open(tmp_path / "header_only" / "header_only.mcap", "wb") as stream:
        stream.write((PLANAR / "planar_flight.mcap").read_bytes()[:60])
    refused([tmp_path / "header_only"], "no message could be recovered")
    partial = killed_writer(tmp_path, 2)
    (tmp_path / "out").mkdir()
    refused([partial], "exists already")
    assert main(["recover", str(partial), "--overwrite"]) == 0
    assert len(bag_messages(tmp_path / "out")) == 2


def test_record_images_names_its_partial_folder(tmp_path, capsys):
    from test_bag_cli import make_images

    make_images(tmp_path / "images", 2)
    assert main(["record", str(tmp_path / "bag"), "--images", str(tmp_path / "images")]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"writing into {re.escape(str(tmp_path))}/\.bag\.partial-\S+ until "
                     r"the bag is closed; if this process is killed, `clidd-bag recover ", out)


@pytest.mark.slow
def test_kill_9_during_a_live_recording_then_recover(tmp_path, ros_domain_id):
    """A real recorder over a real replay, killed with SIGKILL after 8 s: its output does not
    exist, its log names the partial folder, `clidd-bag recover` makes the bag, and it holds
    the messages up to about SAVE_SECONDS before the kill. The topics are small (a pose and a
    CameraInfo at 10 Hz): without the time bound rosbags would still hold them all in its
    1 MiB chunk."""
    out = tmp_path / "out"
    topics = [fixtures.POSE_TOPIC, fixtures.INFO_TOPIC]
    log_path = tmp_path / "recorder.log"
    with open(log_path, "w") as log, open(tmp_path / "player.log", "w") as player_log:
        recorder = subprocess.Popen(
            [*BAG_CLI, "record", str(out), "--topics", *topics, "--discovery-timeout", "90"],
            stdout=log, stderr=subprocess.STDOUT, env=cli_env(), cwd=REPO)
        player = subprocess.Popen(
            [*BAG_CLI, "play", str(PLANAR), "--topics", *topics, "--loop"],
            stdout=player_log, stderr=subprocess.STDOUT, env=cli_env(), cwd=REPO)
        try:
            deadline = time.monotonic() + 120
            while not re.search("^recording ", log_path.read_text(), re.MULTILINE):
                assert recorder.poll() is None and time.monotonic() < deadline, \
                    log_path.read_text() + (tmp_path / "player.log").read_text()
                time.sleep(0.2)
            time.sleep(8)
            recorder.send_signal(signal.SIGKILL)
            killed_ns = time.time_ns()
            assert recorder.wait(timeout=60) == -signal.SIGKILL
        finally:
            for proc, signum in ((recorder, signal.SIGKILL), (player, signal.SIGINT)):
                if proc.poll() is None:
                    proc.send_signal(signum)
                proc.wait(timeout=60)
    text = log_path.read_text()
    found = re.search(r"writing into (\S+) until the bag is closed", text)
    assert found, text
    partial = Path(found[1])
    assert not out.exists() and partial.is_dir(), text
    result = subprocess.run([*BAG_CLI, "recover", str(partial)], capture_output=True,
                            text=True, env=cli_env(), cwd=REPO, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"recovered {out}: "), result.stdout
    with BagReader(out) as reader:
        counts = {t.name: t.count for t in reader.topics().values()}
        last_ns = max(t for _, t, _ in reader.messages())
    print(f"recovered {counts}; the last message {(killed_ns - last_ns) * 1e-9:.2f} s before "
          "the kill")
    assert sorted(counts) == sorted(topics) and min(counts.values()) > 0, counts
    # 1 s of SAVE_SECONDS, the rest for a loaded CPU (the 8 s hold about 80 per topic)
    assert killed_ns - last_ns < 3e9, (counts, (killed_ns - last_ns) * 1e-9)
    assert not partial.exists()
