"""``python -m clear.cluster.carla_servers``: the supervisor in the foreground (``cli.main``)."""

import sys

from clear.cluster.carla_servers.cli import main

sys.exit(main())
