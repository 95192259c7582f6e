import sys

from qmarl.cli import main

sys.exit(main())
