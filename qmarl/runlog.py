"""Old import path of :mod:`qmarl.run.rundir` (temporary alias)."""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("qmarl.run.rundir")
