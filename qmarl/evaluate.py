"""Old import path of :mod:`qmarl.run.evaluate` (temporary alias)."""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("qmarl.run.evaluate")
