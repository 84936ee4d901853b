"""``python -m jaxballast ARGS``: the ``jaxballast`` command (see :mod:`jaxballast.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
