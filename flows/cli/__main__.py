"""`python -m flows.cli ...`: the `ivmp` command."""

import sys

from flows.cli import main

sys.exit(main())
