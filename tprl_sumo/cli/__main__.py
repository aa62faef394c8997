"""`python -m tprl_sumo.cli ARGS` = `tprl ARGS`."""

import sys

from tprl_sumo.cli import main

sys.exit(main())
