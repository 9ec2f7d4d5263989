"""``python -m jaxtma``: the ``jaxtma`` command line (:func:`jaxtma.cli.main`)."""

import sys

from jaxtma.cli import main

if __name__ == "__main__":
    sys.exit(main())
