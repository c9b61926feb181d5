"""The robot double the LeRobot client tests drive, under the name they import it by
(`import robot_double`, with this directory on sys.path): the shipped example
examples/lerobot_robot_double.py, one file for users and tests alike.

It is loaded as the top-level module `robot_double` itself (not re-exported from another
name), so that its classes live in this module: LeRobot looks for the `Robot` class of a
third-party config in the config's own module, and the configs the harness sends to its
worker processes unpickle by this module's name.
"""

import importlib.util
import sys
from pathlib import Path

_SOURCE = Path(__file__).resolve().parents[2] / "examples" / "lerobot_robot_double.py"
_spec = importlib.util.spec_from_file_location(__name__, _SOURCE)
_module = importlib.util.module_from_spec(_spec)
# The import system answers whatever sys.modules holds under this name once this file has
# run: the example's module, with its own globals.
sys.modules[__name__] = _module
_spec.loader.exec_module(_module)
