"""Old import path of :mod:`qmarl.models.nets` (temporary alias)."""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("qmarl.models.nets")
