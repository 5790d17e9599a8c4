"""`python -m node_agent` = `dvf node`."""

import sys

from dvf.cli import main

sys.exit(main(["node", *sys.argv[1:]]))
