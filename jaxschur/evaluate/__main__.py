"""`python -m jaxschur.evaluate [score|train] ...`: the `evaluate` verb on its own (see cli.py)."""

import sys

from jaxschur.evaluate.cli import main

sys.exit(main())
