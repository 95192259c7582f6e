"""Old import path of :mod:`qmarl.learn.trainer` (temporary alias)."""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("qmarl.learn.trainer")
