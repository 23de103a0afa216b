"""atheris fuzz target: CDR Image / CompressedImage bytes -> msg_adapters (see targets.py).

    python fuzz/fuzz_image.py fuzz/corpus/image -max_total_time=600   (or: make fuzz)
"""
import sys

import atheris

with atheris.instrument_imports(include=["msg_adapters", "targets"]):
    import targets


def main() -> None:
    atheris.Setup(sys.argv, targets.image_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
