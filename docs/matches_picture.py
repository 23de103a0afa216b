"""docs/matches.png, the README's picture: two frames of a fixture bag through the package's
extractor and matcher, drawn by the matcher's own debug drawing.

  python docs/matches_picture.py [--bag bags/textured_room] [--out docs/matches.png]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bag", type=Path, default=REPO / "bags/textured_room")
    parser.add_argument("--topic", default="/camera/image_mono")
    parser.add_argument("--frames", type=int, nargs=2, default=(0, 5),
                        help="the two frame indices (default: 0 5)")
    parser.add_argument("--lines", type=int, default=100, help="matches drawn at most")
    parser.add_argument("--out", type=Path, default=REPO / "docs/matches.png")
    args = parser.parse_args(argv)

    import cv2

    from clidd_ros.bagio.reader import open_bag
    from clidd_ros.extractor import Extractor
    from clidd_ros.matching import match
    from clidd_ros.pipeline import draw_matches
    from msg_adapters import image_msg_to_extractor_input

    with open_bag(args.bag) as reader:
        images = [image_msg_to_extractor_input(reader.deserialize(raw, conn.msgtype))
                  for conn, _, raw in reader.messages(reader.connections_for([args.topic]))]
    image0, image1 = (images[index] for index in args.frames)
    extractor = Extractor("A48", device="cpu")
    features0, features1 = extractor(image0), extractor(image1)
    idx0, idx1, _ = match(features0.descriptors, features1.descriptors, method="dual_softmax")
    canvas = draw_matches(image0, image1, features0.keypoints[idx0], features1.keypoints[idx1],
                          args.lines)
    cv2.imwrite(str(args.out), canvas)
    print(f"wrote {args.out}: {len(idx0)} matches")
    return 0


if __name__ == "__main__":
    sys.exit(main())
