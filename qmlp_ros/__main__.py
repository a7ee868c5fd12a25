"""`python -m qmlp_ros` is the `qmlp` command."""

import sys

from qmlp_ros.cli.main import main

sys.exit(main())
