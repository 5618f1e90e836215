"""oracles: labeling functions that tell the mesher which label is at a point."""
from __future__ import annotations

import logging

logging.getLogger("oracles").addHandler(logging.NullHandler())
