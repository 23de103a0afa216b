"""CLIDD network, variant table and weight loading (torch only, no rclpy)."""
from .config import VARIANTS, CliddConfig, get_config
from .network import CLIDD, build_model, count_parameters, fuse_bn

__all__ = ["VARIANTS", "CliddConfig", "get_config", "CLIDD", "build_model", "count_parameters",
           "fuse_bn"]
