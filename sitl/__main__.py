"""``python -m sitl [options]``: the same as ``pmrac-mav sitl [options]``."""

import sys

from pmrac_mav.cli import main

sys.exit(main(["sitl", *sys.argv[1:]]))
