"""`python -m jdem`: the `jdem` command line (`jdem.cli.main`)."""

import sys

from jdem.cli import main

sys.exit(main())
