"""``python -m mock_autopilot``: the mock-autopilot command line."""

import sys

from mock_autopilot.cli import main

sys.exit(main())
