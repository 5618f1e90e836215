"""``python -m imgmesh``: the command line (:mod:`imgmesh.cli`)."""
import sys

from .cli import main

sys.exit(main())
