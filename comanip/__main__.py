import sys

from comanip.cli import main

sys.exit(main())
