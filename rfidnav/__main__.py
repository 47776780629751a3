import sys

from rfidnav.cli import main

sys.exit(main())
