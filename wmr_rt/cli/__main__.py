"""``python -m wmr_rt.cli``: the ``wmr-rt`` command."""

import sys

from wmr_rt.cli.main import main

sys.exit(main())
