"""The `arm` command line: `main` parses and dispatches; one module per command group."""
from arm_ros.cli.main import main

__all__ = ["main"]
