import sys

from nerf.cli import main

sys.exit(main())
