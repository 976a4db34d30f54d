import sys

from nbs_jax.cli import main

sys.exit(main())
