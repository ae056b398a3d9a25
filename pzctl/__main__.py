import sys

from pzctl.cli import main

sys.exit(main())
