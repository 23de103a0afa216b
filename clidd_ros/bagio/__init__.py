"""rosbag2 reading and writing on top of rosbags (no rclpy, no bag parser of our own)."""
from .errors import BagError
from .reader import COMPRESSED_IMAGE, IMAGE, IMAGE_TYPES, BagReader, TopicSummary, open_bag
from .writer import BagWriter

__all__ = ["COMPRESSED_IMAGE", "IMAGE", "IMAGE_TYPES", "BagError", "BagReader", "BagWriter",
           "TopicSummary", "open_bag"]
