"""``python -m mapvla.serving``: the same as ``mapvla serve``."""

from mapvla.serving.command import main

if __name__ == "__main__":
    main()
