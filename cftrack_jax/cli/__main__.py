"""`python -m cftrack_jax.cli ...`: the `cftrack` command."""

import sys

from cftrack_jax import cli

sys.exit(cli.main())
