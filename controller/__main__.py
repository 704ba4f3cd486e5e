"""`python -m orthoglide`: the same as the `orthoglide` command."""

import sys

from orthoglide.cli.main import main

sys.exit(main())
