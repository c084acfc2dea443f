"""``python -m wasd_train.pipeline``: see the package's docstring and ``cli``."""

from .cli import main

main()
