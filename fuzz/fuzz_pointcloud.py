"""atheris fuzz target: CDR PointCloud2 bytes -> the features and matches decoders.

    python fuzz/fuzz_pointcloud.py fuzz/corpus/pointcloud -max_total_time=600   (or: make fuzz)
"""
import sys

import atheris

with atheris.instrument_imports(include=["msg_adapters", "targets"]):
    import targets


def main() -> None:
    atheris.Setup(sys.argv, targets.pointcloud_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
