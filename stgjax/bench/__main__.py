"""``python -m stgjax.bench``: the paper's Table II on SUMO scenarios (``table.main``)."""

import sys

from stgjax.bench import table

sys.exit(table.main())
