"""`clidd-bag record` (images, a video or live topics into a bag) and `clidd-bag play` (a bag
onto live topics)."""
from __future__ import annotations


def add_record_parser(sub) -> None:
    p = sub.add_parser("record", help="images, a video, or live topics -> bag",
                       description="Write a rosbag2 MCAP bag from a folder of images or a "
                       "video file (--images), or from live DDS topics (--topics).")
    p.add_argument("output_bag")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--images", metavar="DIR_OR_VIDEO",
                        help="folder of images (file-name order) or a video file")
    source.add_argument("--topics", nargs="+", metavar="TOPIC",
                        help="live topics to record until Ctrl-C, --duration or --idle-timeout")
    p.add_argument("--topic", default=None, help="image topic in the bag (default "
                   "/camera/image_raw, or /camera/image_raw/compressed with --compressed)")
    p.add_argument("--encoding", default="auto",
                   help="auto (mono8/mono16 for gray, rgb8 for colour), mono8, rgb8, bgr8, "
                   "mono16")
    p.add_argument("--compressed", choices=("jpeg", "png"), default=None,
                   help="write sensor_msgs/CompressedImage in this codec instead of raw Image")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--rate", type=float, default=None,
                   help="frames per second (default: the camera YAML's rate_hz, the video's "
                   "FPS, else 10)")
    p.add_argument("--stamps", choices=("rate", "filenames"), default="rate",
                   help="header stamps from the rate, or file names read as seconds (TUM)")
    p.add_argument("--start-time", type=float, default=None,
                   help="stamp of the first frame in seconds (default: now)")
    p.add_argument("--frame-id", default="camera")
    p.add_argument("--camera-info", metavar="YAML",
                   help="camera YAML (width/height/fx/fy/cx/cy/distortion, or ROS "
                   "camera_calibration format): adds CameraInfo beside the images")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="--topics: stop after S s")
    p.add_argument("--idle-timeout", type=float, default=None,
                   help="--topics: stop S s after the last message")
    p.add_argument("--discovery-timeout", type=float, default=30.0,
                   help="--topics: wait this long for publishers (default 30 s)")
    p.add_argument("--overwrite", action="store_true", help="replace OUTPUT_BAG if it exists")


def add_play_parser(sub) -> None:
    p = sub.add_parser("play", help="publish a bag's topics with recorded timing",
                       description="Publish every (or the chosen) topic of BAG over DDS with "
                       "the recorded message spacing; images with sensor-data QoS.")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start again at the end until Ctrl-C")
    p.add_argument("--topics", nargs="+", default=None, help="only these topics")
    p.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                   help="publish topic FROM as TO (repeatable)")
    p.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS until every image topic's writer is matched "
                        "with --subscribers readers and every reader the graph shows there")
    p.add_argument("--subscribers", type=int, default=1, metavar="N",
                   help="with --wait-for-subscribers: how many readers each image topic "
                        "needs (default 1; 2 for a node and a recorder)")
    p.add_argument("--start-delay", type=float, default=0.5,
                   help="seconds between that and the first message (default 0.5): the "
                        "subscriber makes its own end of the match, under load seconds "
                        "later, and misses what comes before; raise it for short bags")


def run_record(args, stop) -> int:
    if args.topics:
        from ..rosio.bags import record_topics

        counts = record_topics(args.output_bag, args.topics, args.duration, args.idle_timeout,
                               args.discovery_timeout, args.overwrite, stop=stop)
    else:
        from ..bagtools.record import RecordOptions, record_images

        topic = args.topic or ("/camera/image_raw/compressed" if args.compressed
                               else "/camera/image_raw")
        options = RecordOptions(topic=topic, encoding=args.encoding, compressed=args.compressed,
                                jpeg_quality=args.jpeg_quality, rate_hz=args.rate,
                                stamps=args.stamps, start_time_s=args.start_time,
                                frame_id=args.frame_id, camera_info=args.camera_info,
                                max_frames=args.max_frames)
        counts = record_images(args.images, args.output_bag, options, args.overwrite)
    print(f"wrote {args.output_bag}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 128 + stop.signum if stop() else 0


def run_play(args, stop) -> int:
    from ..rosio.bags import play

    counts = play(args.bag, args.rate, args.loop, args.topics, args.remap,
                  args.wait_for_subscribers, args.start_delay, args.subscribers, stop=stop)
    print("published " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0
