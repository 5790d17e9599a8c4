"""`python -m plant` = `dvf plant`."""

import sys

from apps.cli import main

sys.exit(main(["plant", *sys.argv[1:]], commands=("roles",)))
