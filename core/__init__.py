"""Headless engine of subsidence: vertical displacement from two UAV point-cloud epochs.

The package never imports Qt, pyqtgraph or ``app``; it only creates loggers.
"""

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
