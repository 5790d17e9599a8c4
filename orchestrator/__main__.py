"""`python -m orchestrator` = `dvf orchestrator`."""

import sys

from apps.cli import main

sys.exit(main(["orchestrator", *sys.argv[1:]], commands=("roles",)))
