import sys

from lbf.cli import main

sys.exit(main())
