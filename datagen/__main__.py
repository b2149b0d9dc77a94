"""``python -m datagen``: the ``datagen`` command line."""

import sys

from datagen.cli import main

sys.exit(main())
