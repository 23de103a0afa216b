"""rosbag2 reading and writing on top of rosbags (no rclpy, no bag parser of our own; mcap's
stream reader where :func:`recover` reads an MCAP that was never closed)."""
from .errors import BagError
from .reader import COMPRESSED_IMAGE, IMAGE, IMAGE_TYPES, BagReader, TopicSummary, open_bag
from .recover import Recovery, recover
from .writer import BagWriter

__all__ = ["COMPRESSED_IMAGE", "IMAGE", "IMAGE_TYPES", "BagError", "BagReader", "BagWriter",
           "Recovery", "TopicSummary", "open_bag", "recover"]
