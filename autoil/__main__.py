import sys

from autoil.cli import main

sys.exit(main())
