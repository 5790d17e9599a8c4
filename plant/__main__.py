"""`python -m plant` = `dvf plant`."""

import sys

from dvf.cli import main

sys.exit(main(["plant", *sys.argv[1:]]))
