"""`python -m node_agent` = `dvf node`."""

import sys

from apps.cli import main

sys.exit(main(["node", *sys.argv[1:]], commands=("roles",)))
