"""`python -m fleetmap ...` is the `fleetmap` command."""

import sys

from fleetmap.experiments.cli import main

sys.exit(main())
