import sys

from cablegrad.cli.main import main

sys.exit(main())
