import sys

from vvdyno_rt.cli import main

sys.exit(main())
