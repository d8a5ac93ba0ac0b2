"""`python -m flows.cli ...`: the `ivmp` command."""

import sys

from flows.cli import main

if __name__ == "__main__":  # importing the module (walking the package) runs nothing
    sys.exit(main())
