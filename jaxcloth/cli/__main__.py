"""``python -m jaxcloth.cli``: the ``jaxcloth`` command."""

import sys

from jaxcloth.cli import main

sys.exit(main())
