"""``python -m sb3_decil`` runs the command line."""

import sys

from sb3_decil.cli import main

sys.exit(main())
