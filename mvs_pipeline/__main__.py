"""`python -m mvs_pipeline` is the same as the `mvs-recon` command."""

import sys

from .cli import main

sys.exit(main())
