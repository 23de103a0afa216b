"""clidd_ros: one setup.py for colcon (ament_python) and pip.

colcon runs ``setup.py develop/install`` with setup.cfg's script_dir, so every console script
lands in ``lib/clidd_ros`` where ``ros2 run`` looks; pip installs the same entry points into
the environment's ``bin``.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "clidd_ros"
VERSION = "0.1.0"
DESCRIPTION = ("CLIDD local features (keypoints and descriptors) for ROS 2: extractor, "
               "matcher and visual-odometry front-end nodes, Triton fused kernel on GPU, "
               "torch path on CPU.")

# ros2-run names (lib/clidd_ros in a colcon install) and user-facing commands.
SCRIPTS = {
    "extractor": "clidd_ros.nodes.extractor_node:main",
    "matcher": "clidd_ros.nodes.matcher_node:main",
    "vo": "clidd_ros.nodes.vo_node:main",
    "clidd-extractor": "clidd_ros.nodes.extractor_node:main",
    "clidd-matcher": "clidd_ros.nodes.matcher_node:main",
    "clidd-vo": "clidd_ros.nodes.vo_node:main",
    "clidd-bag": "clidd_ros.tools.bag_cli:main",
    "clidd-bench": "clidd_ros.tools.bench_cli:main",
    "clidd-train": "clidd_ros.tools.train_cli:main",
    "clidd-eval": "clidd_ros.tools.eval_cli:main",
    "clidd-export": "clidd_ros.tools.export_cli:main",
}

setup(
    name=PACKAGE,
    version=VERSION,
    description=DESCRIPTION,
    license="BSD-3-Clause",
    python_requires=">=3.10",
    packages=find_packages(include=["clidd_ros", "clidd_ros.*", "msg_adapters",
                                    "msg_adapters.*"]),
    package_data={"clidd_ros": ["fastdds.xml"], "clidd_ros.weights": ["*.pt", "manifest.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        ("share/" + PACKAGE + "/config/presets", glob("config/presets/*.yaml")),
    ],
    install_requires=[
        "numpy>=1.24",
        "opencv-python-headless>=4.8",
        "torch>=2.2,<2.15",
        "pyyaml>=6",
        "tqdm>=4.60",
        "matplotlib>=3.7",
        "mcap>=1.1",
        "mcap-ros2-support>=0.5",
        "rosbags>=0.10",
    ],
    extras_require={
        "ros": ["ros-jazzy-rclpy", "ros-jazzy-common-interfaces", "ros-jazzy-rmw-fastrtps-cpp"],
        "gpu": ["triton>=3.0"],
        "train": ["kornia>=0.7"],
        # CPU inference engines: Extractor(backend="onnxruntime" | "openvino"), clidd-export.
        "engines": ["onnx>=1.16", "onnxruntime>=1.18", "openvino>=2024.0"],
        # `clidd-bag process --engine ray`: many bags on a machine or a Ray cluster.
        "fleet": ["ray>=2.40"],
        "test": ["pytest>=7", "hypothesis>=6", "pytest-timeout>=2"],
    },
    zip_safe=False,
    entry_points={"console_scripts": [f"{name} = {target}" for name, target in SCRIPTS.items()]},
)
