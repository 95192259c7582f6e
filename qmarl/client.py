"""Old import path of :mod:`qmarl.serve.client` (temporary alias)."""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("qmarl.serve.client")
