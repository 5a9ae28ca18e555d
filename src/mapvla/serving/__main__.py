"""``python -m mapvla.serving``: the same as ``mapvla serve``."""

import sys

from mapvla.cli import main

if __name__ == "__main__":
    main(["serve", *sys.argv[1:]])
