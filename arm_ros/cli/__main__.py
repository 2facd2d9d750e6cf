"""`python -m arm_ros.cli`."""
import sys

from arm_ros.cli.main import main

sys.exit(main())
